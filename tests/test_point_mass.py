"""PointMassGoalEnv: a native, batched, seeded TorchRL goal env."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_hcg.envs import PointMassGoalEnv, make_goal_env


@pytest.mark.parametrize("batch_size", [[], [4], [2, 3]])
def test_check_env_specs(batch_size):
    env = PointMassGoalEnv(batch_size=batch_size, seed=0)
    check_env_specs(env)


def test_rollout_layout_and_truncation():
    env = PointMassGoalEnv(batch_size=[8], seed=0)
    T = env.horizon
    td = env.rollout(T)
    assert td.batch_size == (8, T)
    assert td["observation"].shape == (8, T, 4) and td["observation"].dtype == torch.float32
    assert td["achieved_goal"].shape == (8, T, 2) and td["desired_goal"].shape == (8, T, 2)
    assert td["action"].shape == (8, T, 2)
    assert td["next", "reward"].shape == (8, T, 1)
    assert td["next", "reward"].dtype == torch.float32
    torch.testing.assert_close(td["next", "step_count"][0].squeeze(-1), torch.arange(1, T + 1))
    assert td["step_count"].dtype == torch.int64
    trunc = td["next", "truncated"].squeeze(-1)
    assert trunc[:, -1].all() and not trunc[:, :-1].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    assert not td["next", "terminated"].any()
    assert torch.equal(td["next", "is_success"], td["next", "reward"] == 0)
    # goals stay fixed in an episode; positions stay in the box
    assert torch.equal(td["desired_goal"], td["next", "desired_goal"])
    assert (td["next", "achieved_goal"].abs() <= 1).all()


def test_reward_equals_compute_reward():
    env = PointMassGoalEnv(batch_size=[64], seed=1)
    td = env.rollout(env.horizon)
    r = env.compute_reward(td["next", "achieved_goal"], td["next", "desired_goal"])
    assert torch.equal(r, td["next", "reward"])
    # and the step's reward is the sparse rule itself, -1 unless within the tolerance (0.05)
    d = (td["next", "achieved_goal"] - td["next", "desired_goal"]).double().norm(dim=-1, keepdim=True)
    assert torch.equal(td["next", "reward"], -(d > env.tolerance).float())
    # hand values at the boundary
    goal = torch.zeros(3, 2)
    ag = torch.tensor([[0.049, 0.0], [0.0, 0.051], [0.03, 0.04]])  # distances 0.049, 0.051, 0.05
    assert env.tolerance == 0.05
    assert env.compute_reward(ag, goal).squeeze(-1).tolist() == [0.0, -1.0, 0.0]


def test_dynamics():
    env = PointMassGoalEnv(batch_size=[2], seed=0, action_scale=0.1)
    td = env.reset()
    td["achieved_goal"] = torch.tensor([[0.0, 0.0], [0.95, -0.95]])
    td["action"] = torch.tensor([[0.5, -3.0], [1.0, -1.0]])  # out-of-bound action is clipped
    nxt = env.step(td)["next"]
    torch.testing.assert_close(nxt["achieved_goal"], torch.tensor([[0.05, -0.1], [1.0, -1.0]]))
    torch.testing.assert_close(nxt["observation"][:, :2], nxt["achieved_goal"])
    expected_vel = torch.tensor([[0.05, -0.1], [0.05, -0.05]])
    torch.testing.assert_close(nxt["observation"][:, 2:], expected_vel)


def test_seed_determinism():
    a = PointMassGoalEnv(batch_size=[5], seed=7)
    b = PointMassGoalEnv(batch_size=[5], seed=7)
    c = PointMassGoalEnv(batch_size=[5], seed=8)
    torch.manual_seed(0)
    ra = a.rollout(30, break_when_any_done=False)
    torch.manual_seed(0)
    rb = b.rollout(30, break_when_any_done=False)
    assert (ra == rb).all()
    assert not torch.equal(ra["desired_goal"], c.reset()["desired_goal"])
    # set_seed restarts the stream
    a.set_seed(7)
    torch.testing.assert_close(a.reset()["desired_goal"], ra["desired_goal"][:, 0])


def test_partial_reset():
    env = PointMassGoalEnv(batch_size=[4], seed=0)
    td = env.reset()
    td = env.rand_step(td)["next"]
    before = td.clone()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(td)
    keep = [1, 3]
    torch.testing.assert_close(out["desired_goal"][keep], before["desired_goal"][keep])
    torch.testing.assert_close(out["achieved_goal"][keep], before["achieved_goal"][keep])
    assert out["step_count"][keep].eq(1).all() and out["step_count"][[0, 2]].eq(0).all()
    assert not torch.equal(out["desired_goal"][[0, 2]], before["desired_goal"][[0, 2]])


def test_scripted_controller_solves_it():
    env = PointMassGoalEnv(batch_size=[256], seed=0)
    td = env.reset()
    for _ in range(env.horizon):
        delta = td["desired_goal"] - td["achieved_goal"]
        td["action"] = (delta / env.action_scale).clamp(-1, 1)
        td = env.step(td)
        success = td["next", "is_success"]
        td = td["next"]
    assert success.all()


def test_make_goal_env_point_mass():
    env = make_goal_env("PointMassGoal-v0", seed=0, batch_size=[3], max_episode_steps=10)
    assert isinstance(env, PointMassGoalEnv) and env.horizon == 10 and env.batch_size == (3,)
    with pytest.raises(ValueError, match="from_pixels"):
        make_goal_env("PointMassGoal-v0", from_pixels=True)


def test_bad_args():
    with pytest.raises(ValueError, match="horizon"):
        PointMassGoalEnv(horizon=0)
    with pytest.raises(ValueError, match="tolerance"):
        PointMassGoalEnv(tolerance=-1.0)
