"""Relabelling stays correct under ``TensorDictReplayBuffer(prefetch=N)``.

TorchRL runs the sampler (under its replay lock) and then the transform (outside it) in
one worker thread per prefetched batch. The sampler hands its draw to ``HERRelabel``; a
hand-over through one shared attribute let neighbouring threads overwrite each other's
draws (10,295 of 303,104 rows with another batch's goals in the setting below, before the
per-thread hand-over). Each returned row must carry either its stored desired goal or an
achieved goal of its own episode at ``t' >= t``, and the reward of that goal.
"""
from __future__ import annotations

import sys

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose

from torchrl_hcg.data import (
    ClusterSkewedGMM,
    HCGSampler,
    HERRelabel,
    HERSampler,
    NeighbourIndex,
    RelativeGoal,
    ReplayNeighbourIndex,
)
from torchrl_hcg.envs import make_goal_env, make_reward_fn
from torchrl_hcg.modules import GoalNormalizer

TASK = "PointMassGoal-v0"
NUM_EPISODES = 64
PREFETCH = 8
BATCH = 2048
NUM_BATCHES = 40  # the old shared hand-over gave thousands of wrong rows in 40 batches of this setting


@pytest.fixture
def fast_thread_switches():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch often: the race shows in a few batches
    yield
    sys.setswitchinterval(old)


@pytest.fixture(scope="module")
def episodes():
    env = make_goal_env(TASK, seed=0)
    T = env.horizon
    torch.manual_seed(0)
    with torch.no_grad():
        eps = torch.stack([env.rollout(T) for _ in range(NUM_EPISODES)])  # random actions, [n, T]
    env.close()
    n = eps.shape[0]
    eps["episode_id"] = torch.arange(n).unsqueeze(-1).expand(n, T).clone()
    eps["step"] = torch.arange(T).expand(n, T).clone()
    return eps


def _sampler(kind: str, episodes) -> HERSampler:
    if kind == "her":
        return HERSampler("future", replay_k=4)
    normalizer = GoalNormalizer(episodes["observation"].shape[-1], episodes["desired_goal"].shape[-1])
    normalizer.update_from(episodes.reshape(-1))
    index = ReplayNeighbourIndex(normalizer, NeighbourIndex(num_clusters=8, seed=0), max_points=2000,
                                 generator=torch.Generator().manual_seed(1))
    return HCGSampler(index, replay_k=4, num_candidates=4, curriculum=ClusterSkewedGMM(alpha=-0.5))


def _wrong_rows(batch, episodes, reward_fn) -> int:
    ep, t = batch["episode_id"], batch["step"]
    goal = batch["desired_goal"]
    T = episodes.shape[1]
    own = (goal == episodes["desired_goal"][ep, t]).all(-1)
    future_ag = episodes["next", "achieved_goal"][ep]  # [B, T, G]: the row's own episode
    later = torch.arange(T).unsqueeze(0) >= t.unsqueeze(-1)  # t' >= t
    hindsight = ((future_ag == goal.unsqueeze(1)).all(-1) & later).any(-1)
    goal_ok = (own | hindsight) & (batch["next", "desired_goal"] == goal).all(-1)
    expected = reward_fn(batch["next", "achieved_goal"], goal).reshape(batch["next", "reward"].shape)
    reward_ok = (batch["next", "reward"] == expected).all(-1)
    mask_ok = torch.where(batch["her_mask"], hindsight, own)
    return int((~(goal_ok & reward_ok & mask_ok)).sum())


@pytest.mark.parametrize("kind", ["her", "hcg"])
def test_prefetch_relabels_each_batch_with_its_own_draw(kind, episodes, fast_thread_switches):
    reward_fn = make_reward_fn(TASK)
    sampler = _sampler(kind, episodes)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(NUM_EPISODES * episodes.shape[1], ndim=2),
        sampler=sampler,
        transform=Compose(HERRelabel(reward_fn, sampler=sampler), RelativeGoal()),
        dim_extend=0,
        batch_size=BATCH,
        prefetch=PREFETCH,
        generator=torch.Generator().manual_seed(0),
    )
    rb.extend(episodes)
    if kind == "hcg":  # a fitted curriculum: the SIR path draws the goals
        sampler.index.rebuild(rb)
        payload = sampler.index.index.payload
        sampler.update_curriculum(payload["goal_feature"], sampler.index.index.cluster_of_points)
        assert sampler.curriculum.is_fitted
    wrong = rows = 0
    errors: list[str] = []
    for _ in range(NUM_BATCHES):
        try:
            batch = rb.sample()
        except RuntimeError as err:  # e.g. "HERRelabel found no hindsight goals"
            errors.append(str(err))
            continue
        assert batch.shape == (BATCH,)
        wrong += _wrong_rows(batch, episodes, reward_fn)
        rows += batch.numel()
    assert wrong == 0 and not errors, (
        f"{wrong} of {rows} rows carry a goal or reward not of their own draw; "
        f"{len(errors)} sampling errors{', first: ' + errors[0] if errors else ''}"
    )
    assert rows == NUM_BATCHES * BATCH
