"""tests for torchrl_hcg.objectives.value and the TorchRL-loss surface of GoalDDPGLoss/HCGDDPGLoss:
value estimators (make_value_estimator), reduction, priorities, priority weights, keys"""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl.objectives.value import TD0Estimator, TD1Estimator

from torchrl_hcg.modules import make_goal_actor_critic
from torchrl_hcg.objectives import ClippedTD0Estimator, GoalDDPGLoss, HCGValueEstimator
from torchrl_hcg.objectives.value import TargetQValues


def _batch(n=8, reward=-1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {"observation": torch.randn(n, 4, generator=g), "desired_goal": torch.randn(n, 2, generator=g),
           "achieved_goal": torch.randn(n, 2, generator=g)}
    nxt = {k: v + 0.1 for k, v in obs.items()}
    reward = reward if torch.is_tensor(reward) else torch.full((n, 1), reward)
    return TensorDict({**obs, "action": torch.rand(n, 2, generator=g) * 2 - 1,
                       "next": {**nxt, "reward": reward, "done": torch.zeros(n, 1, dtype=torch.bool),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def _loss(**kwargs):
    torch.manual_seed(0)
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, **kwargs)
    SoftUpdate(loss, eps=0.95)  # a target updater is associated, as in training
    return loss


def _constant_critic(loss, value):
    last = [m for m in loss.value_network.module.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)
    SoftUpdate(loss, eps=0.0).step()  # target <- online


# ---------------------------------------------------------------------- estimators
def test_clipped_td0_is_torchrl_td0_clipped():
    torch.manual_seed(0)
    next_value = torch.randn(16, 1) * 10
    td = _batch(16, reward=-torch.randint(0, 2, (16, 1)).float())
    td["next", "terminated"][::5] = True
    plain = TD0Estimator(gamma=0.9, value_network=None).value_estimate(td, next_value=next_value)
    clipped = ClippedTD0Estimator(gamma=0.9).value_estimate(td, next_value=next_value)
    assert torch.equal(clipped, plain.clamp(-1 / (1 - 0.9), 0.0))
    assert bool((clipped[::5] == td["next", "reward"][::5]).all())  # terminated: no bootstrap
    free = ClippedTD0Estimator(gamma=0.9, clip_min=-math.inf, clip_max=None).value_estimate(td, next_value=next_value)
    assert torch.equal(free, plain)
    with pytest.raises(ValueError, match="clip_min"):
        ClippedTD0Estimator(gamma=0.9, clip_min=1.0, clip_max=0.0)


def test_clipped_td0_reads_the_next_value_key_as_td3_writes_it():
    td = _batch(4)
    td["next", "state_action_value"] = torch.full((4, 1), -1.0)
    est = ClippedTD0Estimator(gamma=0.5)  # targets clipped to [-2, 0]
    assert torch.allclose(est.value_estimate(td), torch.full((4, 1), -1 + 0.5 * -1.0))
    est.set_keys(value="q", reward="r")  # keys are configurable
    td["next", "q"] = torch.full((4, 1), -1.0)
    td["next", "r"] = torch.zeros(4, 1)
    assert torch.allclose(est.value_estimate(td), torch.full((4, 1), -0.5))


def test_the_loss_uses_its_value_estimator():
    loss = _loss(gamma=0.9)
    assert isinstance(loss.value_estimator, ClippedTD0Estimator) and loss.target_bounds == (-1 / (1 - 0.9), 0.0)
    _constant_critic(loss, -4.0)
    td = _batch(reward=-1.0)
    assert torch.allclose(loss(td.clone())["target_value"], torch.tensor(-1 + 0.9 * -4.0))
    loss.make_value_estimator(gamma=0.5)  # a new γ: target and clipping follow
    assert loss.gamma == 0.5 and loss.target_bounds == (-2.0, 0.0)
    assert torch.allclose(loss(td.clone())["target_value"], torch.tensor(-2.0))  # -1 - 2 clipped to -2
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.5)  # TorchRL's, unclipped
    assert type(loss.value_estimator) is TD0Estimator
    assert torch.allclose(loss(td.clone())["target_value"], torch.tensor(-3.0))
    loss.make_value_estimator(ValueEstimators.TD1, gamma=0.5)
    assert type(loss.value_estimator) is TD1Estimator
    custom = ClippedTD0Estimator(gamma=0.5, clip_min=-2.5)
    assert loss.make_value_estimator(custom).value_estimator is custom
    assert torch.allclose(loss(td.clone())["target_value"], torch.tensor(-2.5))


def test_unclipped_target_equals_torchrl_ddpg_loss():
    torch.manual_seed(1)
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    ours = GoalDDPGLoss(actor, critic, gamma=0.9, clip_return=False)
    theirs = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    theirs.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    SoftUpdate(ours, eps=0.9), SoftUpdate(theirs, eps=0.9)
    td = _batch()
    # same initial targets (both copied from the online networks)
    target = theirs.value_estimator.value_estimate(td.clone(), target_params=theirs._cached_target_params).squeeze(-1)
    assert torch.allclose(ours.value_target(td)[0], target, atol=1e-6)
    assert torch.allclose(ours(td.clone())["loss_value"], theirs(td.clone())["loss_value"], atol=1e-6)


# ---------------------------------------------------------------------- reduction, priorities, weights
def test_reduction_none_sum_mean():
    td = _batch(16)
    mean = _loss(reduction="mean")(td.clone())
    total = _loss(reduction="sum")(td.clone())
    none = _loss(reduction="none")(td.clone())
    for key in ("loss_value", "loss_actor"):
        assert none[key].shape == (16,) and mean[key].shape == ()
        assert torch.allclose(none[key].mean(), mean[key], atol=1e-6), key
        assert torch.allclose(none[key].sum(), total[key], atol=1e-5), key
    with pytest.raises(ValueError, match="reduction must be one of"):
        _loss(reduction="max")


def test_priorities_are_written_to_the_priority_key():
    loss = _loss(gamma=0.9)
    td = _batch()
    out = loss(td)
    pred = loss.value_network(td.select(*loss.value_network.in_keys).clone())["state_action_value"].squeeze(-1)
    target, _ = loss.value_target(td)
    assert torch.allclose(td["td_error"], (pred - target).square(), atol=1e-6)
    assert torch.allclose(out["td_error"], (pred - target).abs().mean(), atol=1e-6)  # the logged scalar
    loss.set_keys(priority="my_priority")
    td = _batch()
    loss(td)
    assert "my_priority" in td and "td_error" not in td


def _per_buffer(data, seed):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), sampler=PrioritizedSampler(len(data), 1.0, 1.0),
                                batch_size=16, priority_key="td_error", generator=torch.Generator().manual_seed(seed))
    rb.extend(data)
    return rb


def test_a_prioritized_sampler_composes():
    data = _batch(64, reward=-torch.randint(0, 2, (64, 1)).float(), seed=3)
    loss = _loss(gamma=0.9)
    rb, ref = _per_buffer(data.clone(), 0), _per_buffer(data.clone(), 0)
    batch = rb.sample()
    assert "priority_weight" in batch
    out = loss(batch)
    # the value loss is weighted by the importance weights TorchRL's sampler wrote
    pred = loss.call_net("value", batch).squeeze(-1)
    target, _ = loss.value_target(batch)
    w = batch["priority_weight"]
    assert torch.allclose(out["loss_value"], ((pred - target).square() * w).sum() / w.sum(), atol=1e-6)
    rb.update_tensordict_priority(batch)  # the loss's priorities, as TorchRL's DDPGLoss gives them
    ref_batch = ref.sample()
    assert torch.equal(ref_batch["index"], batch["index"])
    ref.update_priority(ref_batch["index"], (pred - target).square().detach())
    draws = torch.stack([rb.sample()["index"] for _ in range(5)])
    assert torch.equal(draws, torch.stack([ref.sample()["index"] for _ in range(5)]))
    # and the update did change what is drawn (against a buffer whose priorities were not updated)
    fresh = _per_buffer(data.clone(), 0)
    fresh.sample()
    assert not torch.equal(draws, torch.stack([fresh.sample()["index"] for _ in range(5)]))


def test_priority_weights_can_be_ignored():
    td = _batch()
    td["priority_weight"] = torch.linspace(0.1, 1.0, 8)
    weighted = _loss(gamma=0.9)(td.clone())["loss_value"]
    plain = _loss(gamma=0.9, use_prioritized_weights=False)(td.clone())["loss_value"]
    reference = _loss(gamma=0.9)(td.exclude("priority_weight"))["loss_value"]
    assert torch.equal(plain, reference) and not torch.allclose(weighted, plain)


def test_every_key_is_configurable():
    td = _batch()
    renamed = td.clone()
    renamed.rename_key_(("next", "reward"), ("next", "r"))
    renamed.rename_key_(("next", "terminated"), ("next", "term"))
    renamed.rename_key_(("next", "done"), ("next", "d"))
    loss = _loss(gamma=0.9)
    loss.set_keys(reward="r", terminated="term", done="d")
    assert loss.value_estimator.tensor_keys.reward == "r"  # forwarded to the estimator
    reference = _loss(gamma=0.9)
    assert torch.equal(loss(renamed)["loss_value"], reference(td)["loss_value"])
    assert ("next", "r") in loss.in_keys
    assert loss.tensor_keys.action == "action"


def test_target_q_values_takes_the_min_over_an_ensemble():
    torch.manual_seed(0)
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    params = TensorDict.from_module(critic)
    other = params.clone().apply(lambda p: p + 0.3 * torch.randn_like(p) if p.requires_grad else p)
    stacked = torch.stack([params, other])
    pts = _batch(5).exclude("next")
    q_pi, q_a = TargetQValues(actor, critic, TensorDict.from_module(actor), stacked)(pts)
    q1 = TargetQValues(actor, critic, TensorDict.from_module(actor), params)(pts)
    q2 = TargetQValues(actor, critic, TensorDict.from_module(actor), other)(pts)
    assert torch.allclose(q_pi, torch.minimum(q1[0], q2[0])) and torch.allclose(q_a, torch.minimum(q1[1], q2[1]))
    assert TargetQValues(actor, critic, TensorDict.from_module(actor), params)(pts.exclude("action"))[1] is None


def test_hcg_estimator_settings_validated():
    from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex
    from torchrl_hcg.modules import GoalNormalizer

    index = ReplayNeighbourIndex(GoalNormalizer(4, 2), NeighbourIndex(num_clusters=2))
    with pytest.raises(ValueError, match="lipschitz"):
        HCGValueEstimator(gamma=0.9, index=index, target_values=None, lipschitz=-1.0)
    with pytest.raises(ValueError, match="familiarity must be one of"):
        HCGValueEstimator(gamma=0.9, index=index, target_values=None, familiarity="x")


def test_diagnose_every_computes_the_terms_on_every_kth_call_only():
    """With use_bound=False and diagnose_every=3, calls 0, 3, 6 compute Eq. 6's terms (the
    neighbour search among them) and the others do not; every call returns the next value
    unchanged, and a skipped call's diagnostics are NaN with the computed call's keys."""
    from helpers import coded_episodes

    from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex, make_episode_buffer
    from torchrl_hcg.modules import GoalNormalizer

    T = 10
    rb = make_episode_buffer(capacity=20 * T, horizon=T)
    rb.extend(coded_episodes(range(8), T))
    index = ReplayNeighbourIndex(GoalNormalizer(2, 2), NeighbourIndex(num_clusters=4, radius=100.0),
                                 generator=torch.Generator().manual_seed(0))
    index.rebuild(rb)
    assert not index.is_empty
    seen = []

    def target_values(pts):
        seen.append(pts.shape[0])
        return torch.full(pts.shape, -1.0), (torch.full(pts.shape, -1.0) if "action" in pts else None)

    est = HCGValueEstimator(gamma=0.9, index=index, target_values=target_values, use_bound=False, diagnose_every=3)
    td = coded_episodes([3], T)[0][:4]
    nv = torch.tensor([[-2.0], [-30.0], [-0.5], [-4.0]])
    computed = []
    for call in range(7):
        before = len(seen)
        out = est.bootstrap_value(td, nv)
        assert torch.equal(out, nv)  # the plain next value, whether or not the terms were computed
        d = est.diagnostics()
        assert float(d["hcg/replaced_fraction"]) == 0.0
        computed.append(not math.isnan(float(d["hcg/mean_neighbours"])))
        if call % 3:
            assert len(seen) == before  # no neighbour values asked for
    assert computed == [True, False, False, True, False, False, True]
    assert seen  # the computed calls did look up neighbours' values
    keys = set(est.diagnostics())
    est.bootstrap_value(td, nv)
    assert set(est.diagnostics()) == keys  # a cycle's nanmean sees the same keys on every step
    assert est.prefetch(td) is td and "neighbours" not in td["next"]  # nothing prefetched for skipped steps
    with pytest.raises(ValueError, match="diagnose_every must be an integer >= 1"):
        HCGValueEstimator(gamma=0.9, index=index, target_values=None, use_bound=False, diagnose_every=0)
    with pytest.raises(ValueError, match="allowed only with use_bound=False"):
        HCGValueEstimator(gamma=0.9, index=index, target_values=None, diagnose_every=2)


def test_eps2_defaults_to_the_threshold_tied_to_eq5():
    """eps2=None (the default of the estimator, the loss and the recipe) is 1/(L*eps1), eps1
    the index's radius: 1/(5 * 2) = 0.1 here; 1/(5 * 1) = 0.2 with the recipe's radius 1."""
    from types import SimpleNamespace

    from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex
    from torchrl_hcg.modules import GoalNormalizer
    from torchrl_hcg.objectives import HCGDDPGLoss
    from torchrl_hcg.trainers import build_trainer

    index = ReplayNeighbourIndex(GoalNormalizer(4, 2), NeighbourIndex(num_clusters=2, radius=2.0))
    est = HCGValueEstimator(gamma=0.9, index=index, target_values=lambda td: (None, None))
    assert est.eps2 == pytest.approx(0.1)
    assert HCGValueEstimator(gamma=0.9, index=index, target_values=None, eps2=1.0).eps2 == 1.0
    torch.manual_seed(0)
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    assert HCGDDPGLoss(actor, critic, index, lipschitz=2.0).hcg_estimator.eps2 == pytest.approx(0.25)
    with pytest.raises(ValueError, match="index.index.radius"):
        HCGValueEstimator(gamma=0.9, index=SimpleNamespace(), target_values=None)
    with pytest.raises(ValueError, match="give eps2"):
        HCGValueEstimator(gamma=0.9, index=index, target_values=None, lipschitz=0.0)
    # the recipe's hcg.eps2=null gives the loss the same value as the library default
    trainer = build_trainer({"env": {"name": "PointMassGoal-v0"}, "replay": {"size": 2000},
                             "model": {"hidden": [16]}, "hcg": {"num_clusters": 4, "radius": 0.5}})
    try:
        assert trainer.loss.hcg_estimator.eps2 == pytest.approx(1 / (5.0 * 0.5))
    finally:
        trainer.collector.shutdown()
