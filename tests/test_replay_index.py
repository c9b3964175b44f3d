import torch
from helpers import coded_episodes

from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex, make_episode_buffer
from torchrl_hcg.modules import GoalNormalizer

T = 10


def _index(**kw):
    return ReplayNeighbourIndex(
        GoalNormalizer(2, 2), NeighbourIndex(num_clusters=4, radius=100.0),
        generator=torch.Generator().manual_seed(0), **kw
    )


def test_indexed_set_holds_original_and_hindsight_goals():
    rb = make_episode_buffer(capacity=20 * T, horizon=T)
    rb.extend(coded_episodes(range(6), T))
    idx = _index(max_points=400, hindsight_fraction=0.5)
    idx.rebuild(rb)
    p = idx.index.payload
    assert idx.num_points == min(400, 2 * 6 * T)
    her = p[: idx.num_points // 2]
    orig = p[idx.num_points // 2 :]
    assert bool((orig["desired_goal"] == -100).all())  # original goals
    # hindsight goals: a future post-step achieved goal of the same episode
    assert torch.equal(her["desired_goal"][:, 0], her["observation"][:, 0])
    assert bool((her["desired_goal"][:, 1] >= her["observation"][:, 1] + 1).all())
    assert torch.equal(p["goal_feature"], p["desired_goal"] - p["achieved_goal"])
    assert idx.version == 1
    # is_hindsight marks exactly the points under hindsight goals
    assert idx.is_hindsight.shape == (idx.num_points,)
    assert torch.equal(idx.is_hindsight, p["desired_goal"][:, 0] != -100)


def test_empty_and_tiny_buffers():
    idx = _index()
    rb = make_episode_buffer(capacity=20 * T, horizon=T)
    idx.rebuild(rb)  # empty buffer: empty index, no crash
    assert idx.is_empty
    q = idx.query(coded_episodes([0], T)[0])
    assert q.shape == torch.Size([T, 8]) and not q["mask"].any()
    rb.extend(coded_episodes([0], T))
    idx.rebuild(rb)
    q = idx.query(coded_episodes([0], T)[0])
    assert q["mask"].any()
    assert bool((idx.assign(coded_episodes([0], T)[0]) >= 0).all())


def test_absolute_goal_space():
    rb = make_episode_buffer(capacity=20 * T, horizon=T)
    rb.extend(coded_episodes(range(3), T))
    idx = _index(goal_space="absolute")
    idx.rebuild(rb)
    p = idx.index.payload
    assert torch.equal(p["goal_feature"], p["desired_goal"])
