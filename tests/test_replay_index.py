import pytest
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


# ---------------------------------------------------------------------- max_points=None: the whole buffer (issue 22)
def _flat(p):
    """The stored transition (e * T + t) of each indexed point, from its coded observation (e, t)."""
    return (p["observation"][:, 0] * T + p["observation"][:, 1]).long()


@pytest.mark.parametrize("h, n_her, n_orig", [(0.5, 60, 60), (0.75, 180, 60), (0.6, 90, 60), (1.0, 60, 0),
                                              (0.0, 0, 60)])
def test_whole_buffer_indexes_every_transition_and_its_hindsight_share(h, n_her, n_orig):
    rb = make_episode_buffer(capacity=20 * T, horizon=T)
    rb.extend(coded_episodes(range(6), T))  # N = 60 stored transitions
    idx = _index(max_points=None, hindsight_fraction=h)
    idx.rebuild(rb)
    assert idx.num_points == n_her + n_orig  # N / (1 - h), or N at h = 1
    assert int(idx.is_hindsight.sum()) == n_her
    p = idx.index.payload
    flat = _flat(p)
    her, orig = flat[:n_her], flat[n_her:]
    # every transition exactly once under its original goal
    assert torch.equal(orig.sort().values, torch.arange(60)) if n_orig else orig.numel() == 0
    assert bool((p["desired_goal"][n_her:] == -100).all())
    # hindsight copies: each transition floor(n_her / N) times, the rest at most once more
    counts = torch.bincount(her, minlength=60)
    assert int(counts.min()) == n_her // 60 and int(counts.max()) <= n_her // 60 + (n_her % 60 > 0)
    # hindsight goals: a future post-step achieved goal of the same episode
    g = p["desired_goal"][:n_her]
    assert torch.equal(g[:, 0], p["observation"][:n_her, 0])
    assert bool((g[:, 1] >= p["observation"][:n_her, 1] + 1).all())


def test_whole_buffer_spellings_and_checks():
    assert _index(max_points="all").max_points is None
    assert _index(max_points=None).max_points is None
    for bad in (0, -5, 2.5, "everything", True):
        with pytest.raises(ValueError, match="max_points must be a positive int, None or 'all'"):
            _index(max_points=bad)


def test_whole_buffer_switches_to_ivf_above_flat_max_size():
    rb = make_episode_buffer(capacity=40 * T, horizon=T)
    rb.extend(coded_episodes(range(30), T))
    idx = ReplayNeighbourIndex(GoalNormalizer(2, 2), NeighbourIndex(num_clusters=4, radius=100.0, flat_max_size=100),
                               max_points=None, generator=torch.Generator().manual_seed(0))
    idx.rebuild(rb)
    assert idx.num_points == 600 and idx.index.index_type == "ivf"
    q = idx.query(coded_episodes([3], T)[0])
    assert bool(q["mask"].any(-1).all())


def test_builder_wires_and_checks_max_index_points():
    from omegaconf import OmegaConf

    from torchrl_hcg.trainers import build_trainer
    from torchrl_hcg.trainers.builder import validate_config

    base = {"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "hcg", "size": 1000}, "model": {"hidden": [8]}}
    for value, expected in ((None, None), ("all", None), (500, 500)):
        cfg = OmegaConf.create({**base, "hcg": {"max_index_points": value}})
        validate_config(cfg)
        trainer = build_trainer(cfg)
        try:
            assert trainer.replay_buffer.sampler.index.max_points == expected
        finally:
            trainer.collector.shutdown()
    trainer = build_trainer(base)  # unset: the default cap
    try:
        assert trainer.replay_buffer.sampler.index.max_points == 100_000
    finally:
        trainer.collector.shutdown()
    with pytest.raises(ValueError, match=r"hcg\.max_index_points='most' is not allowed; expected a number >= 1 "
                                         r"or 'all'"):
        validate_config({**base, "hcg": {"max_index_points": "most"}})
