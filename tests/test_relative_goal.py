import pytest
import torch
from helpers import coded_episodes, l2_reward
from tensordict import TensorDict
from torchrl.envs import Compose

from torchrl_hcg.data import HERRelabel, HERSampler, RelativeGoal, make_episode_buffer
from torchrl_hcg.envs import make_goal_env


def test_root_and_next():
    td = TensorDict({"desired_goal": torch.tensor([[1.0, 2.0]]), "achieved_goal": torch.tensor([[0.5, 0.5]]),
                     "next": {"desired_goal": torch.tensor([[1.0, 2.0]]),
                              "achieved_goal": torch.tensor([[1.0, 0.0]])}}, [1])
    out = RelativeGoal()(td)
    assert out["relative_goal"].tolist() == [[0.5, 1.5]]
    assert out["next", "relative_goal"].tolist() == [[0.0, 2.0]]


def test_after_relabel_is_never_stale():
    sampler = HERSampler("future")
    rb = make_episode_buffer(capacity=100, horizon=10, sampler=sampler, batch_size=256,
                             transform=Compose(HERRelabel(l2_reward(), sampler=sampler), RelativeGoal()))
    rb.extend(coded_episodes(range(5), 10))
    b = rb.sample()
    assert b["her_mask"].any()
    assert torch.equal(b["relative_goal"], b["desired_goal"] - b["achieved_goal"])
    assert torch.equal(b["next", "relative_goal"], b["next", "desired_goal"] - b["next", "achieved_goal"])


def test_custom_keys_and_errors():
    td = TensorDict({"g": torch.ones(2, 3), "ag": torch.zeros(2, 3)}, [2])
    out = RelativeGoal(desired_goal_key="g", achieved_goal_key="ag", out_key="rg")(td)
    assert bool((out["rg"] == 1).all())
    with pytest.raises(KeyError, match="RelativeGoal needs"):
        RelativeGoal()(TensorDict({"desired_goal": torch.ones(2, 3)}, [2]))
    with pytest.raises(ValueError, match="differ"):
        RelativeGoal()(TensorDict({"desired_goal": torch.ones(2, 3), "achieved_goal": torch.ones(2, 2)}, [2]))


def test_as_env_transform():
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(make_goal_env("PointMassGoal-v0", seed=0), RelativeGoal())
    roll = env.rollout(5)
    assert torch.allclose(roll["relative_goal"], roll["desired_goal"] - roll["achieved_goal"])
    assert torch.allclose(roll["next", "relative_goal"], roll["next", "desired_goal"] - roll["next", "achieved_goal"])
