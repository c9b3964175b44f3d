"""tests for torchrl_hcg.data.neighbour_query: the neighbour search at sampling time, and
results made ahead of their use (a block, a prefetch thread) used only while they hold"""
from __future__ import annotations

import copy
import pickle
import sys

import pytest
import torch
from helpers import coded_episodes
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_hcg.data import NeighbourIndex, NeighbourQuery, RelativeGoal, ReplayNeighbourIndex, make_episode_buffer
from torchrl_hcg.modules import GoalNormalizer, make_goal_actor_critic
from torchrl_hcg.objectives import HCGDDPGLoss

T = 10


def _index(normalizer=None) -> ReplayNeighbourIndex:
    # coded episodes: observation (id, t), goals (id, t): radius 3 gives each next state neighbours
    normalizer = GoalNormalizer(2, 2) if normalizer is None else normalizer
    return ReplayNeighbourIndex(normalizer, NeighbourIndex(num_clusters=4, radius=3.0),
                                generator=torch.Generator().manual_seed(0))


def _buffer(index, n_eps=6, **kw):
    rb = make_episode_buffer(capacity=20 * T, horizon=T, batch_size=12, generator=torch.Generator().manual_seed(0),
                             **kw)
    rb.extend(coded_episodes(range(n_eps), T))
    index.rebuild(rb)
    rb.append_transform(RelativeGoal())
    rb.append_transform(NeighbourQuery(index))
    return rb


def test_the_transform_writes_the_index_query_of_the_next_states():
    index = _index()
    batch = _buffer(index).sample()
    carried = batch["next", "neighbours"]
    fresh = index.query(batch["next"], gather=False)
    assert carried.batch_size == torch.Size([12]) and carried["index"].shape == (12, 8)
    for key in ("index", "distance", "mask"):
        assert torch.equal(carried[key], fresh[key]), key
    assert bool(carried["mask"].any())  # the test has neighbours to compare
    assert carried["version"].tolist() == [index.version] * 12 and index.is_current(carried)


def test_a_rebuild_or_a_normaliser_update_makes_a_result_stale():
    index = _index()
    rb = _buffer(index)
    carried = rb.sample()["next", "neighbours"]
    index.rebuild(rb)
    assert not index.is_current(carried)  # another build
    carried = rb.sample()["next", "neighbours"]
    assert index.is_current(carried)
    index.normalizer.update_from(coded_episodes([7], T).reshape(-1))
    assert not index.is_current(carried)  # the same build, other features
    assert not index.is_current(carried.exclude("version"))  # unstamped: never current


def test_an_empty_index_gives_no_neighbours():
    index = _index()
    rb = make_episode_buffer(capacity=20 * T, horizon=T, batch_size=5, transform=NeighbourQuery(index))
    rb.extend(coded_episodes(range(2), T))  # never built
    carried = rb.sample()["next", "neighbours"]
    assert carried["index"].shape == (5, 8) and not carried["mask"].any()
    assert bool((carried["index"] == -1).all()) and bool(torch.isinf(carried["distance"]).all())


def test_keys_are_configurable_and_missing_input_is_named():
    index = _index()
    rb = _buffer(index)
    rb._transform[-1] = NeighbourQuery(index, in_key="next", out_key=("hcg", "nb"))
    batch = rb.sample()
    assert ("next", "hcg", "nb", "index") in batch.keys(True, True)
    with pytest.raises(KeyError, match="next states at 'next'"):
        NeighbourQuery(index)(TensorDict({"observation": torch.zeros(2, 2)}, [2]))


def test_the_index_pickles_and_copies_without_its_lock():
    index = _index()
    _buffer(index)
    for clone in (copy.deepcopy(index), pickle.loads(pickle.dumps(index))):
        q = coded_episodes([1], T)[0]
        assert torch.equal(clone.query(q, gather=False)["index"], index.query(q, gather=False)["index"])


def _index_and_loss():
    torch.manual_seed(0)
    actor, critic, normalizer = make_goal_actor_critic(2, 2, 2, hidden=(16,))
    index = _index(normalizer)
    # a small L and eps2 = 1e9: every next state with neighbours is unfamiliar, so the bound acts
    return index, HCGDDPGLoss(actor, critic, index, gamma=0.9, lipschitz=0.1, eps2=1e9)


@pytest.fixture
def fast_thread_switches():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    yield
    sys.setswitchinterval(old)


def test_prefetched_batches_give_the_targets_of_a_fresh_search(fast_thread_switches):
    """``prefetch=4`` worker threads search while the main thread rebuilds the index and updates
    the normaliser: a result is used only if current, so every target equals the one of a fresh
    search, and no query reads a half-built index."""
    index, loss = _index_and_loss()
    eps = coded_episodes(range(12), T)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20, ndim=2), batch_size=64, prefetch=4, dim_extend=0,
                                generator=torch.Generator().manual_seed(0))
    rb.extend(eps)
    index.rebuild(rb)
    rb.append_transform(RelativeGoal())
    rb.append_transform(NeighbourQuery(index))
    current = stale = 0
    for i in range(40):
        batch = rb.sample()
        carried = batch["next", "neighbours"]
        ok = index.is_current(carried)
        current, stale = current + ok, stale + (not ok)
        if ok:
            assert torch.equal(carried["index"], index.query(batch["next"], gather=False)["index"])
        target, info = loss.value_target(batch)
        fresh, fresh_info = loss.value_target(batch.exclude(("next", "neighbours")))
        assert torch.equal(target, fresh)
        assert info["hcg/replaced_fraction"] == fresh_info["hcg/replaced_fraction"]
        if i % 4 == 3:  # the trainer's order: new statistics, then a rebuild
            index.normalizer.update_from(eps[i % 12].reshape(-1))
            index.rebuild(rb)
    assert stale >= 1 and current >= 1  # both paths ran
    assert loss.hcg_estimator.last_terms["replaced"].any()  # the bound acted: the targets depend on neighbours
