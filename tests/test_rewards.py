"""Vectorised sparse rewards == the envs' own ``compute_reward``."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from torchrl_hcg.envs import (
    FetchReward,
    HandReachReward,
    HandReward,
    PointMassGoalEnv,
    PointMassReward,
    make_reward_fn,
)

gym.register_envs(gymnasium_robotics)

N = 512


@pytest.fixture(scope="module")
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def _env(env_id: str):
    env = gym.make(env_id)
    env.reset(seed=0)
    return env


def _unit(rng, n, d):
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _check_against_env(reward_fn, unwrapped, ag: np.ndarray, dg: np.ndarray, per_sample=False):
    ours = reward_fn(torch.as_tensor(ag), torch.as_tensor(dg))
    assert ours.shape == (ag.shape[0], 1) and ours.dtype == torch.float32
    if per_sample:
        ref = np.array([unwrapped.compute_reward(a, d, None) for a, d in zip(ag, dg)])
    else:
        ref = unwrapped.compute_reward(ag, dg, None)
    ref = torch.as_tensor(np.asarray(ref, dtype=np.float32)).reshape(-1, 1)
    torch.testing.assert_close(ours, ref, rtol=0, atol=0)
    success = reward_fn.success(torch.as_tensor(ag), torch.as_tensor(dg))
    assert success.dtype == torch.bool
    assert torch.equal(success, ours == 0)
    # both outcomes must occur, or the test says little
    assert 0.05 < success.float().mean().item() < 0.95, success.float().mean()
    return ours


def test_fetch_reward_matches_env(rng):
    env = _env("FetchPush-v4")
    u = env.unwrapped
    reward_fn = make_reward_fn("FetchPush-v4")
    assert isinstance(reward_fn, FetchReward)
    assert reward_fn.distance_threshold == u.distance_threshold
    dg = np.stack([u._sample_goal() for _ in range(N)])
    thr = u.distance_threshold
    radius = np.concatenate(
        [
            rng.uniform(0, 2 * thr, N // 2),
            thr * (1 + rng.choice([-1, 1], N // 2) * rng.uniform(1e-6, 1e-3, N // 2)),  # near thr
        ]
    )
    ag = dg + _unit(rng, N, 3) * radius[:, None]
    _check_against_env(reward_fn, u, ag, dg)
    # float32 inputs (as stored in a replay buffer): same decision as the env on those numbers
    ag32, dg32 = ag.astype(np.float32), dg.astype(np.float32)
    _check_against_env(reward_fn, u, ag32.astype(np.float64), dg32.astype(np.float64))
    env.close()


def _random_rotation_quat(rng, n, max_angle):
    angle = rng.uniform(0, max_angle, n)
    axis = _unit(rng, n, 3)
    return np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], -1)


def _quat_mul(q0, q1):
    from gymnasium_robotics.utils import rotations

    return rotations.quat_mul(q0, q1)


@pytest.mark.parametrize(
    "env_id",
    ["HandManipulateBlockRotateXYZ-v1", "HandManipulateEgg-v1", "HandManipulatePen-v1"],
)
def test_hand_reward_matches_env(env_id, rng):
    env = _env(env_id)
    u = env.unwrapped
    reward_fn = make_reward_fn(env_id)
    assert isinstance(reward_fn, HandReward)
    for attr in (
        "distance_threshold",
        "rotation_threshold",
        "target_position",
        "target_rotation",
        "ignore_z_target_rotation",
    ):
        assert getattr(reward_fn, attr) == getattr(u, attr), attr
    dg = np.stack([u._sample_goal() for _ in range(N)])
    # perturb position (radius around the threshold) and rotation (angle around the threshold)
    radius = rng.uniform(0, 1.6 * u.distance_threshold, N)
    angle_max = 2.5 * u.rotation_threshold
    if u.ignore_z_target_rotation:
        # the z Euler angle is ignored: rotate the achieved pose a lot, so the z part matters
        angle_max = 4 * u.rotation_threshold
    ag = dg.copy()
    ag[:, :3] += _unit(rng, N, 3) * radius[:, None]
    ag[:, 3:] = _quat_mul(_random_rotation_quat(rng, N, angle_max), dg[:, 3:])
    # some far-away goals, and some exact copies
    ag[:32] = np.stack([u._sample_goal() for _ in range(32)])
    ag[32:48] = dg[32:48]
    # Pen's batched compute_reward is broken (euler_a[2] = euler_b[2] overwrites a batch row),
    # so compare with per-sample calls there
    _check_against_env(reward_fn, u, ag, dg, per_sample=True)
    if not u.ignore_z_target_rotation:
        _check_against_env(reward_fn, u, ag, dg, per_sample=False)
    env.close()


def test_hand_reward_ignores_position_when_env_does():
    fn = HandReward(target_position="ignore", target_rotation="xyz")
    ag = torch.tensor([[5.0, 5.0, 5.0, 1.0, 0.0, 0.0, 0.0]])
    dg = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    assert fn(ag, dg).item() == 0.0
    fn_pos = HandReward(target_position="random", target_rotation="ignore")
    dg2 = torch.tensor([[5.0, 5.0, 5.0, 0.0, 1.0, 0.0, 0.0]])
    assert fn_pos(ag, dg2).item() == 0.0
    assert fn(ag, dg2).item() == -1.0


def test_hand_reach_reward_matches_env(rng):
    env = _env("HandReach-v3")
    u = env.unwrapped
    reward_fn = make_reward_fn("HandReach-v3")
    assert isinstance(reward_fn, HandReachReward)
    assert reward_fn.distance_threshold == u.distance_threshold
    dg = np.stack([u._sample_goal() for _ in range(N)])
    radius = rng.uniform(0, 2 * u.distance_threshold, N)
    ag = dg + _unit(rng, N, 15) * radius[:, None]
    _check_against_env(reward_fn, u, ag, dg)
    env.close()


def test_point_mass_reward_matches_env():
    env = PointMassGoalEnv(batch_size=[N], seed=0)
    reward_fn = make_reward_fn("PointMassGoal-v0")
    assert isinstance(reward_fn, PointMassReward)
    assert reward_fn.tolerance == env.tolerance
    g = torch.Generator().manual_seed(0)
    dg = torch.rand(N, 2, generator=g) * 2 - 1
    ag = dg + torch.randn(N, 2, generator=g) * env.tolerance
    r = reward_fn(ag, dg)
    torch.testing.assert_close(r, env.compute_reward(ag, dg), rtol=0, atol=0)
    ref = -((ag - dg).double().norm(dim=-1, keepdim=True) > env.tolerance).float()
    torch.testing.assert_close(r, ref, rtol=0, atol=0)
    assert 0.05 < (r == 0).float().mean() < 0.95
    assert make_reward_fn("PointMassGoal-v0", tolerance=0.2).tolerance == 0.2


@pytest.mark.parametrize(
    "reward_fn,dim",
    [(FetchReward(), 3), (HandReward(), 7), (HandReachReward(), 15), (PointMassReward(), 2)],
)
def test_shapes_dtypes_and_broadcasting(reward_fn, dim):
    g = torch.Generator().manual_seed(dim)
    ag = torch.randn(4, 5, dim, generator=g)
    dg = torch.randn(5, dim, generator=g)
    if dim == 7:  # Hand goals carry a unit quaternion, as the env's do: for |q| < 1, q * conj(q) = |q|^2 < 1
        # is a rotation of 2 acos(|q|^2) in the env's compute_reward too, so (ag, ag) would not succeed
        # (unseeded, this test failed for about 9 % of draws)
        ag[..., 3:] = torch.nn.functional.normalize(ag[..., 3:], dim=-1)
        dg[..., 3:] = torch.nn.functional.normalize(dg[..., 3:], dim=-1)
    r = reward_fn(ag, dg)
    assert r.shape == (4, 5, 1) and r.dtype == torch.float32
    assert set(r.unique().tolist()) <= {-1.0, 0.0}
    assert reward_fn(ag[0, 0], ag[0, 0]).shape == (1,)
    assert reward_fn(ag[0, 0], ag[0, 0]).item() == 0.0
    s = reward_fn.success(ag, dg)
    assert s.shape == (4, 5, 1) and s.dtype == torch.bool


@pytest.mark.parametrize("reward_fn", [FetchReward(), HandReward(), PointMassReward()])
def test_shape_mismatch_raises(reward_fn):
    with pytest.raises(ValueError, match=r"\(8, 3\).*\(8, 4\)"):
        reward_fn(torch.zeros(8, 3), torch.zeros(8, 4))


def test_wrong_goal_dim_raises():
    with pytest.raises(ValueError, match="last dimension 7"):
        HandReward()(torch.zeros(2, 3), torch.zeros(2, 3))


def test_make_reward_fn_rejects_dense_and_unknown():
    with pytest.raises(ValueError, match="sparse"):
        make_reward_fn("FetchPushDense-v4")
    with pytest.raises(ValueError, match="Known goal tasks"):
        make_reward_fn("NotAnEnv-v0")
    with pytest.raises(ValueError, match="target_rotation"):
        HandReward(target_rotation="sideways")
