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


def test_layer_norm_after_each_hidden_linear_same_linear_weights():
    """model.layer_norm: Linear -> LayerNorm -> ReLU in every hidden layer of both networks; the
    Linear layers draw the same initial weights as without it, and each hidden activation is
    normalised (zero mean, unit variance per row before the LayerNorm's affine, which starts at 1, 0)."""
    torch.manual_seed(3)
    plain = make_goal_actor_critic(4, 2, 3, hidden=(16, 8))
    torch.manual_seed(3)
    normed = make_goal_actor_critic(4, 2, 3, hidden=(16, 8), layer_norm=True)
    for p_mod, n_mod in zip(plain[:2], normed[:2]):
        p_lin = [m for m in p_mod.module.mlp if isinstance(m, torch.nn.Linear)]
        n_lin = [m for m in n_mod.module.mlp if isinstance(m, torch.nn.Linear)]
        assert all(torch.equal(a.weight, b.weight) for a, b in zip(p_lin, n_lin))
        kinds = [type(m).__name__ for m in n_mod.module.mlp]
        assert kinds == ["Linear", "LayerNorm", "ReLU", "Linear", "LayerNorm", "ReLU", "Linear"]
        assert not any(isinstance(m, torch.nn.LayerNorm) for m in p_mod.module.mlp)
    actor = normed[0].module
    x = actor.normalizer.features(*(_td()[k] for k in ("observation", "desired_goal", "achieved_goal")))
    h = actor.mlp[1](actor.mlp[0](x))
    assert torch.allclose(h.mean(-1), torch.zeros(6), atol=1e-5)
    assert torch.allclose(h.var(-1, unbiased=False), torch.ones(6), atol=1e-3)
