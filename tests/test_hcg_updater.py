"""HCGUpdater keeps the HCG index and curriculum current from a buffer, without a trainer;
HCGHook is a thin adapter over it (and works without a loss)."""
from types import SimpleNamespace

import pytest
import torch
from helpers import coded_episodes, l2_reward
from torchrl.envs import Compose

from torchrl_hcg.data import (
    HCGSampler,
    HCGUpdater,
    HERRelabel,
    NeighbourIndex,
    RelativeGoal,
    ReplayNeighbourIndex,
    ValidityLoss,
    make_episode_buffer,
)
from torchrl_hcg.modules import GoalNormalizer
from torchrl_hcg.trainers.hcg import HCGHook

T = 10


class CountingLoss:
    """Every indexed point is valid; counts the cache drops."""

    def __init__(self):
        self.invalidations = 0
        self.validity_calls = 0

    def validity(self, points, exclude=None):
        self.validity_calls += 1
        return torch.ones(points.shape[0], dtype=torch.bool)

    def invalidate_cache(self):
        self.invalidations += 1


def _episodes(n, start=0):
    eps = coded_episodes(range(start, start + n), T)
    eps["achieved_goal"] = eps["achieved_goal"] + 0.1 * torch.randn(n, T, 2)
    eps["next", "achieved_goal"] = eps["next", "achieved_goal"] + 0.1 * torch.randn(n, T, 2)
    return eps


def _parts(seed=0):
    torch.manual_seed(seed)
    index = ReplayNeighbourIndex(GoalNormalizer(2, 2), NeighbourIndex(num_clusters=4, radius=10.0, seed=0),
                                 generator=torch.Generator().manual_seed(1))
    sampler = HCGSampler(index, num_candidates=4)
    rb = make_episode_buffer(400, T, sampler=sampler, batch_size=64,
                             transform=Compose(HERRelabel(l2_reward(), sampler=sampler), RelativeGoal()),
                             generator=torch.Generator().manual_seed(seed))
    return rb, sampler, index


def test_schedules_follow_rebuild_every_and_curriculum_every():
    rb, sampler, index = _parts()
    loss = CountingLoss()
    assert isinstance(loss, ValidityLoss)
    hcg = HCGUpdater(rb, loss, rebuild_every=6, curriculum_every=3, validity_points=64, min_valid=1,
                     generator=torch.Generator().manual_seed(2))
    assert hcg.sampler is sampler and hcg.index is index  # found through the buffer
    versions = []
    for i in range(5):  # 2 episodes per extend: the first builds (empty index), then every 6 episodes
        eps = _episodes(2, 2 * i)
        rb.extend(eps)
        hcg.after_extend(eps)
        versions.append(index.version)
    assert versions == [1, 1, 1, 2, 2]
    assert loss.invalidations == 2  # one per rebuild
    fitted = []
    for _ in range(7):
        rb.sample()
        hcg.after_update()
        fitted.append(sampler.curriculum.num_updates)
    assert fitted == [0, 0, 1, 1, 1, 2, 2]
    assert loss.invalidations == 2 + 7 and loss.validity_calls == 2
    m = hcg.metrics()
    assert m["hcg/valid_fraction"] == 1.0 and m["hcg/index_points"] == index.num_points
    assert {"hcg/entropy_p_he", "hcg/entropy_p_skewed", "hcg/entropy_p_ve"} <= set(m)


class ParityLoss:
    """F > eps2 exactly at the points of even episodes (coded in observation[:, 0]); records
    the points and the ``exclude`` rows it was asked about."""

    def __init__(self):
        self.calls = []

    def validity(self, points, exclude=None):
        self.calls.append((points, exclude))
        return points["observation"][:, 0].long() % 2 == 0

    def invalidate_cache(self):
        pass


@pytest.mark.parametrize("p_ve_points", ["all", "hindsight"])
def test_p_ve_is_fitted_on_the_valid_points_only(p_ve_points):
    rb, sampler, index = _parts()
    loss = ParityLoss()
    hcg = HCGUpdater(rb, loss, rebuild_every=100, curriculum_every=1, validity_points=48, min_valid=1,
                     p_ve_points=p_ve_points, generator=torch.Generator().manual_seed(2))
    eps = _episodes(6)
    rb.extend(eps)
    hcg.after_extend(eps)
    seen = []
    fit = sampler.update_curriculum
    sampler.update_curriculum = lambda feats, clusters: seen.append((feats, clusters)) or fit(feats, clusters)
    rb.sample()
    hcg.after_update()
    (points, exclude), = loss.calls
    assert points.shape[0] == 48 < index.num_points  # validity_points of the indexed points
    payload = index.index.payload
    # exclude names each point's own row of the index (its own value is not its neighbour)
    assert torch.equal(payload[exclude]["observation"], points["observation"])
    valid = points["observation"][:, 0].long() % 2 == 0
    keep = valid & (index.is_hindsight[exclude] if p_ve_points == "hindsight" else True)
    assert 0 < int(keep.sum()) < 48
    (feats, clusters), = seen
    assert torch.equal(feats, payload["goal_feature"][exclude][keep])
    assert torch.equal(clusters, index.index.cluster_of_points[exclude][keep])
    assert hcg.metrics()["hcg/valid_fraction"] == pytest.approx(valid.float().mean().item())
    # fewer valid points than min_valid: the curriculum falls back to every eligible point
    hcg.min_valid = int(keep.sum()) + 1
    rb.sample()
    hcg.after_update()
    (points, exclude), (feats, _) = loss.calls[-1], seen[-1]
    eligible = index.is_hindsight[exclude] if p_ve_points == "hindsight" else torch.ones(48, dtype=torch.bool)
    assert torch.equal(feats, payload["goal_feature"][exclude][eligible])


def test_updater_without_loss_or_sampler():
    rb, sampler, index = _parts()
    hcg = HCGUpdater(rb, None, rebuild_every=2, curriculum_every=1, min_valid=1)
    eps = _episodes(4)
    rb.extend(eps)
    hcg.after_extend(4)
    rb.sample()
    hcg.after_update()  # no loss: every evaluated indexed point counts as valid
    assert sampler.curriculum.is_fitted and "hcg/valid_fraction" not in hcg.metrics()
    bare = HCGUpdater(None, index=index)  # curriculum-free ablation: only the index is kept
    with pytest.raises(RuntimeError, match="no replay buffer"):
        bare.rebuild()
    bare.bind(rb)
    fits, version = sampler.curriculum.num_updates, index.version
    for _ in range(bare.curriculum_every):
        bare.after_update()
    assert sampler.curriculum.num_updates == fits  # no sampler: it never fits a curriculum
    bare.rebuild()
    assert index.version == version + 1
    with pytest.raises(ValueError, match="needs an index"):
        HCGUpdater(None)


def test_hook_accepts_no_loss_and_drives_the_updater():
    rb, sampler, index = _parts()
    hook = HCGHook(index, sampler, None, rebuild_every=2, curriculum_every=1, min_valid=1)
    trainer = SimpleNamespace(replay_buffer=rb)
    eps = _episodes(4)
    rb.extend(eps)
    hook.after_extend(trainer, eps)  # used to crash: loss.invalidate_cache() on None
    rb.sample()
    hook.after_cycle(trainer)
    assert sampler.curriculum.is_fitted and hook.index.num_points > 0
    hook.min_valid = 7
    assert hook.updater.min_valid == 7
    state = hook.state_dict()
    assert {k: state[k] for k in ("episodes_since", "cycles", "stats")} == {
        "episodes_since": 0, "cycles": 1, "stats": hook.metrics()}
    built = hook.index.index.states.clone()
    # a fresh hook restored from the state rebuilds the same index from the buffer's rows
    # (the normaliser moved on since the build: the rows' features are those of then)
    index.normalizer.update_from(_episodes(4).reshape(-1))
    then = state["index"]["last_build"]["normalizer"]
    assert any(not torch.equal(v, then[k]) for k, v in index.normalizer.state_dict().items())
    rb2, sampler2, index2 = _parts()
    rb2.extend(eps)
    index2.normalizer.load_state_dict(index.normalizer.state_dict())
    other = HCGHook(index2, sampler2, None, rebuild_every=2, curriculum_every=1, min_valid=1)
    other.load_state_dict(state)
    assert other.updater.episodes_since == 0 and other.index.is_empty  # rebuilt once the buffer is known
    other.after_extend(SimpleNamespace(replay_buffer=rb2), eps[:0])
    assert torch.equal(other.index.index.states, built)
    # a state without the index (an older checkpoint) rebuilds from the whole buffer at the next extend
    hook.load_state_dict({k: state[k] for k in ("episodes_since", "cycles", "stats")})
    assert hook.updater.episodes_since == hook.rebuild_every


def test_hook_and_updater_draw_the_same():
    curricula = []
    for via_hook in (False, True):
        rb, sampler, index = _parts(seed=3)
        kwargs = dict(rebuild_every=4, curriculum_every=2, validity_points=32, min_valid=1,
                      generator=torch.Generator().manual_seed(5))
        loss = CountingLoss()
        if via_hook:
            hook = HCGHook(index, sampler, loss, **kwargs)
            trainer = SimpleNamespace(replay_buffer=rb)
            def extend(e, hook=hook, trainer=trainer):
                hook.after_extend(trainer, e)

            def update(hook=hook, trainer=trainer):
                hook.after_cycle(trainer)
        else:
            hcg = HCGUpdater(rb, loss, **kwargs)
            extend, update = hcg.after_extend, hcg.after_update
        torch.manual_seed(7)
        for i in range(4):
            eps = _episodes(2, 2 * i)
            rb.extend(eps)
            extend(eps)
            rb.sample()
            update()
        curricula.append((sampler.curriculum.loc.clone(), sampler.curriculum.cluster_weights.clone()))
    assert torch.equal(curricula[0][0], curricula[1][0]) and torch.equal(curricula[0][1], curricula[1][1])
