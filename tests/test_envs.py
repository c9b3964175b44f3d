"""make_goal_env: one key layout, truncation only, clear errors."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_hcg.envs import GOAL_TASKS, horizon, make_goal_env, task_family
from torchrl_hcg.envs.goal_env import _ensure_registered

FLOAT_KEYS = ["observation", "achieved_goal", "desired_goal"]
FLAG_KEYS = ["done", "terminated", "truncated", "is_success"]


@pytest.fixture(scope="module")
def fetch_reach_rollout():
    env = make_goal_env("FetchReach-v4", seed=0)
    td = env.rollout(horizon("FetchReach-v4"), break_when_any_done=False)
    env.close()
    return td


def _check_layout(td, T):
    for key in FLOAT_KEYS + ["action"]:
        assert td[key].dtype == torch.float32, key
    for key in FLOAT_KEYS + ["reward"]:
        assert td["next", key].dtype == torch.float32, key
    for key in FLAG_KEYS:
        assert td["next", key].dtype == torch.bool, key
        assert td["next", key].shape == (T, 1), key
    assert td["step_count"].dtype == torch.int64 and td["step_count"].shape == (T, 1)
    assert td["next", "step_count"].dtype == torch.int64
    assert td["next", "reward"].shape == (T, 1)
    assert set(td["next", "reward"].unique().tolist()) <= {-1.0, 0.0}


def test_fetch_reach_layout(fetch_reach_rollout):
    td = fetch_reach_rollout
    T = 50
    assert td.batch_size == (T,)
    _check_layout(td, T)
    assert td["observation"].shape == (T, 10)
    assert td["achieved_goal"].shape == (T, 3) and td["desired_goal"].shape == (T, 3)
    assert td["action"].shape == (T, 4)


def test_fetch_truncation_at_horizon(fetch_reach_rollout):
    td = fetch_reach_rollout
    T = 50
    torch.testing.assert_close(td["step_count"].squeeze(-1), torch.arange(T))
    torch.testing.assert_close(td["next", "step_count"].squeeze(-1), torch.arange(1, T + 1))
    truncated = td["next", "truncated"].squeeze(-1)
    assert truncated[-1] and not truncated[:-1].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    assert not td["next", "terminated"].any()


def test_is_success_equals_zero_reward(fetch_reach_rollout):
    td = fetch_reach_rollout
    assert torch.equal(td["next", "is_success"], td["next", "reward"] == 0)


def test_is_success_with_reached_goal():
    # put the desired goal on the gripper: success and reward 0 right away
    env = make_goal_env("FetchReach-v4", seed=1)
    td = env.reset()
    gym_env = env._env.unwrapped  # GoalGymEnv: the (first) gymnasium env
    gym_env.goal = td["achieved_goal"].double().numpy().copy()
    td["action"] = torch.zeros(4)
    td = env.step(td)
    assert td["next", "is_success"].all() and (td["next", "reward"] == 0).all()
    env.close()


def test_check_env_specs_fetch():
    env = make_goal_env("FetchReach-v4", seed=0)
    check_env_specs(env)
    env.close()


def test_fetch_seed_determinism():
    a = make_goal_env("FetchPush-v4", seed=3).reset()
    b = make_goal_env("FetchPush-v4", seed=3).reset()
    c = make_goal_env("FetchPush-v4", seed=4).reset()
    torch.testing.assert_close(a["desired_goal"], b["desired_goal"])
    torch.testing.assert_close(a["observation"], b["observation"])
    assert not torch.equal(a["desired_goal"], c["desired_goal"])


def test_max_episode_steps_override():
    env = make_goal_env("FetchReach-v4", seed=0, max_episode_steps=7)
    td = env.rollout(7, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).tolist() == [False] * 6 + [True]
    env.close()


def test_point_mass_same_layout_as_fetch(fetch_reach_rollout):
    pm = make_goal_env("PointMassGoal-v0", seed=0)
    td = pm.rollout(pm.horizon)
    _check_layout(td, pm.horizon)
    keys = lambda t: set(t.keys(include_nested=True, leaves_only=True))  # noqa: E731
    assert keys(td) == keys(fetch_reach_rollout)


def test_non_goal_env_raises():
    with pytest.raises(ValueError) as err:
        make_goal_env("Pendulum-v1")
    msg = str(err.value)
    assert "Pendulum-v1" in msg and "not a goal env" in msg
    for key in ("observation", "achieved_goal", "desired_goal"):
        assert key in msg
    assert "found ['observation']" in msg


def test_unknown_id_raises():
    with pytest.raises(ValueError) as err:
        make_goal_env("NoSuchEnv-v9")
    msg = str(err.value)
    assert "NoSuchEnv-v9" in msg and "not registered" in msg
    for env_id in ("FetchPush-v4", "HandManipulateEgg-v1", "HandReach-v3", "PointMassGoal-v0"):
        assert env_id in msg
    with pytest.raises(ValueError, match="Known goal tasks"):
        horizon("NoSuchEnv-v9")


def test_dense_goal_env_rejected():
    with pytest.raises(ValueError, match="sparse"):
        make_goal_env("FetchReachDense-v4")


def test_goal_tasks_registered_with_horizons():
    _ensure_registered()
    expected = {"fetch": 50, "hand": 100, "hand_reach": 50, "point_mass": 25}
    for env_id, family in GOAL_TASKS.items():
        if family != "point_mass":
            assert env_id in gym.registry, env_id
            assert gym.spec(env_id).kwargs.get("reward_type") == "sparse", env_id
        assert horizon(env_id) == expected[family], env_id
        assert task_family(env_id) == family
    for env_id in (
        "FetchReach-v4",
        "FetchPush-v4",
        "FetchSlide-v4",
        "FetchPickAndPlace-v4",
        "HandManipulateBlockRotateXYZ-v1",
        "HandManipulateEgg-v1",
        "HandManipulatePen-v1",
        "HandReach-v3",
        "PointMassGoal-v0",
    ):
        assert env_id in GOAL_TASKS
    # inferred from the prefix for goal ids outside GOAL_TASKS; rejected otherwise
    assert task_family("FetchReachDense-v4") == "fetch"
    with pytest.raises(ValueError, match="cannot be inferred"):
        task_family("Pendulum-v1")


@pytest.mark.parametrize("env_id", ["HandManipulateEgg-v1", "HandReach-v3"])
def test_hand_env_layout(env_id):
    env = make_goal_env(env_id, seed=0, max_episode_steps=5)
    td = env.rollout(5, break_when_any_done=False)
    _check_layout(td, 5)
    G = 7 if env_id.startswith("HandManipulate") else 15
    assert td["achieved_goal"].shape == (5, G)
    assert td["action"].shape == (5, 20)
    assert torch.equal(td["next", "is_success"], td["next", "reward"] == 0)
    env.close()
