import pytest
import torch
from tensordict import TensorDict

from torchrl_hcg.modules import GoalNormalizer, make_goal_actor_critic


def _td(n=6):
    torch.manual_seed(0)
    return TensorDict(
        {"observation": torch.randn(n, 4), "desired_goal": torch.randn(n, 2), "achieved_goal": torch.randn(n, 2)}, [n]
    )


def test_goal_input_variants_and_shapes():
    td = _td()
    for goal_input, dim in (("absolute", 6), ("relative", 6), ("both", 8)):
        actor, critic, norm = make_goal_actor_critic(4, 2, 3, hidden=(16,), goal_input=goal_input, max_action=2.0)
        assert norm.feature_dim == dim
        out = critic(actor(td.clone()))
        assert out["action"].shape == (6, 3) and out["state_action_value"].shape == (6, 1)
        assert bool((out["action"].abs() <= 2.0).all())


def test_relative_goal_is_computed_from_current_keys():
    norm = GoalNormalizer(4, 2, goal_input="relative")
    td = _td()
    f1 = norm.features(td["observation"], td["desired_goal"], td["achieved_goal"])
    # shifting goal and achieved goal together leaves g - g_s, so the features, unchanged
    f2 = norm.features(td["observation"], td["desired_goal"] + 3, td["achieved_goal"] + 3)
    assert torch.allclose(f1, f2)


def test_actor_and_critic_share_one_normaliser():
    actor, critic, norm = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    assert actor.module.normalizer is norm and critic.module.normalizer is norm
    td = _td(100)
    norm.update_from(td)
    assert torch.allclose(norm.obs.mean, td["observation"].mean(0), atol=1e-6)
    assert torch.allclose(norm.rel_goal.mean, (td["desired_goal"] - td["achieved_goal"]).mean(0), atol=1e-6)


def test_bad_goal_input():
    with pytest.raises(ValueError, match="goal_input must be one of"):
        GoalNormalizer(4, 2, goal_input="relatve")
