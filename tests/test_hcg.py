"""tests for torchrl_hcg.objectives.hcg: the Eq. 6 target inside the loss, by hand"""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex
from torchrl_hcg.modules import GoalNormalizer
from torchrl_hcg.objectives import HCGDDPGLoss, native_bf16, resolve_neighbour_dtype

GAMMA = 0.9


class ZeroActor(nn.Module):
    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.zeros(1))

    def forward(self, obs, dg, ag):
        return torch.zeros(*obs.shape[:-1], 1) * self.w


class LinearCritic(nn.Module):
    """Q(s, g, a) = -s_0 + a_0."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(1))

    def forward(self, obs, dg, ag, a):
        return self.w * (-obs[..., :1] + a[..., :1])


def _loss(eps2, lipschitz, use_bound=True, bound_mode="replace", familiarity="threshold", min_neighbours=1,
          bound_values="unfamiliar"):
    keys = ["observation", "desired_goal", "achieved_goal"]
    actor = TensorDictModule(ZeroActor(), in_keys=keys, out_keys=["action"])
    critic = TensorDictModule(LinearCritic(), in_keys=[*keys, "action"], out_keys=["state_action_value"])
    # a fresh normaliser is the identity (mean 0, std 1): features are the raw values
    index = ReplayNeighbourIndex(GoalNormalizer(1, 1), NeighbourIndex(num_clusters=1, num_neighbours=4, radius=1.0))
    # indexed points (s, g, ag, a): P1 s=2.5, g~=0, a=+1; P2 s=1.5, g~=0.2, a=-1; P3 s=-4 (far)
    obs = torch.tensor([[2.5], [1.5], [-4.0]])
    dg = torch.tensor([[0.0], [0.2], [0.0]])
    ag = torch.zeros(3, 1)
    payload = TensorDict({"observation": obs, "desired_goal": dg, "achieved_goal": ag,
                          "action": torch.tensor([[1.0], [-1.0], [0.0]]), "goal_feature": dg - ag}, [3])
    index.index.build(obs, dg - ag, payload)
    index.version += 1
    loss = HCGDDPGLoss(actor, critic, index, gamma=GAMMA, lipschitz=lipschitz, eps2=eps2, use_bound=use_bound,
                       action_l2=0.0, bound_mode=bound_mode, familiarity=familiarity,
                       min_neighbours=min_neighbours, bound_values=bound_values)
    return loss


def _batch(next_s):
    n = len(next_s)
    s = torch.tensor(next_s).view(n, 1)
    z = torch.zeros(n, 1)
    return TensorDict({"observation": s, "desired_goal": z, "achieved_goal": z, "action": z,
                       "next": {"observation": s, "desired_goal": z, "achieved_goal": z, "reward": -torch.ones(n, 1),
                                "done": torch.zeros(n, 1, dtype=torch.bool),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def test_unfamiliar_state_uses_lipschitz_bound():
    # next state s=2, g~=0: Q'(s, pi) = -2. Neighbours: P1 d=0.5, P2 d=0.5+0.2=0.7 (P3 beyond eps1).
    # Eq. 4: F = 1/max(|-2 - -2.5|, |-2 - -1.5|) = 1/0.5 = 2  <=  eps2 = 3: unfamiliar.
    # Eq. 6: max(Q(P1, a1) - L d1, Q(P2, a2) - L d2) = max(-1.5 - 2*0.5, -2.5 - 2*0.7) = -2.5
    # target = r + gamma * (-2.5) = -1 - 2.25 = -3.25
    loss = _loss(eps2=3.0, lipschitz=2.0)
    target, info = loss.value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-3.25])
    assert info["hcg/replaced_fraction"].item() == 1.0
    assert info["hcg/mean_F"].item() == pytest.approx(2.0)
    assert info["hcg/unfamiliar_bound_gap"].item() == pytest.approx(-2.5 - -2.0)
    assert "hcg/bound_gap" not in info  # logged with bound_values="all" only
    info = _loss(eps2=3.0, lipschitz=2.0, bound_values="all").value_target(_batch([2.0]))[1]
    assert info["hcg/bound_gap"].item() == info["hcg/unfamiliar_bound_gap"].item() == pytest.approx(-0.5)


def test_bound_values_unfamiliar_computes_q_of_actions_only_where_the_bound_acts():
    # next states s=2 (neighbours P1, P2) and s=1.8 (P1 d=0.7, P2 d=0.3+0.2=0.5); Q'(s, pi) = -s.
    # s=2: F = 1/max(0.5, 0.5) = 2; s=1.8: F = 1/max(|-1.8+2.5|, |-1.8+1.5|) = 1/0.7 = 1.43.
    # eps2 = 1.5 flags s=1.8 alone: its bound max(-1.5 - 2*0.7, -2.5 - 2*0.5) = -2.9, target -1 + 0.9*-2.9;
    # s=2 keeps -1 + 0.9*-2 = -2.8
    batch = _batch([2.0, 1.8])
    expected = [-2.8, -1 + GAMMA * -2.9]
    for mode in ("unfamiliar", "all"):
        loss = _loss(eps2=1.5, lipschitz=2.0, bound_values=mode)
        target, info = loss.value_target(batch)
        assert target.tolist() == pytest.approx(expected), mode
        assert info["hcg/unfamiliar_fraction"].item() == 0.5
        assert info["hcg/unfamiliar_bound_gap"].item() == pytest.approx(-2.9 - -1.8)
        est = loss.value_estimator
        assert est.cached[:2].all() and not est.cached[2]  # Q'(s_i, pi(s_i)) of both neighbours (F)
        # Q'(s_i, a_i): both neighbours are s=1.8's, so both are computed either way ...
        assert est.cached_action[:2].all()
        terms = loss.bound_terms(batch)
        if mode == "unfamiliar":  # ... but s=2's bound is not: -inf, and no bound_gap over it
            assert terms["bound"][0].item() == float("-inf") and "hcg/bound_gap" not in info
        else:  # max(-1.5 - 2*0.5, -2.5 - 2*0.7) = -2.5
            assert terms["bound"][0].item() == pytest.approx(-2.5)
            assert info["hcg/bound_gap"].item() == pytest.approx(((-2.5 + 2.0) + (-2.9 + 1.8)) / 2)
    # a familiar batch computes no Q'(s_i, a_i) at all by default
    loss = _loss(eps2=1.0, lipschitz=2.0)
    loss.value_target(_batch([2.0]))
    assert loss.value_estimator.cached[:2].all() and not loss.value_estimator.cached_action.any()
    loss = _loss(eps2=1.0, lipschitz=2.0, bound_values="all")
    loss.value_target(_batch([2.0]))
    assert loss.value_estimator.cached_action[:2].all()
    with pytest.raises(ValueError, match=r"bound_values must be one of \['unfamiliar', 'all'\], got 'some'"):
        _loss(eps2=1.0, lipschitz=2.0, bound_values="some")


def test_bound_mode_max_only_raises_the_value():
    # same case as above: the bound -2.5 is below Q'(s, pi) = -2, so "max" keeps -2
    loss = _loss(eps2=3.0, lipschitz=2.0, bound_mode="max")
    target, info = loss.value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-1 + GAMMA * -2.0])
    assert info["hcg/replaced_fraction"].item() == 0.0
    # with L = 0 the bound is max(-1.5, -2.5) = -1.5 > -2: "max" takes it, as "replace" does
    for mode in ("max", "replace"):
        target, info = _loss(eps2=3.0, lipschitz=0.0, bound_mode=mode).value_target(_batch([2.0]))
        assert target.tolist() == pytest.approx([-1 + GAMMA * -1.5]) and info["hcg/replaced_fraction"].item() == 1.0
    with pytest.raises(ValueError, match="bound_mode must be 'replace'"):
        _loss(eps2=3.0, lipschitz=2.0, bound_mode="min")


def test_familiar_state_keeps_usual_target():
    # F = 2 > eps2 = 1: familiar, value Q'(s, pi) = -2, target = -1 + 0.9 * -2 = -2.8
    loss = _loss(eps2=1.0, lipschitz=2.0)
    target, info = loss.value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-2.8])
    assert info["hcg/replaced_fraction"].item() == 0.0


def test_no_neighbour_keeps_usual_target_and_mixed_batch():
    # s=4: no indexed point within eps1 = 1 -> usual target -1 + 0.9 * -4 = -4.6
    loss = _loss(eps2=3.0, lipschitz=2.0)
    target, info = loss.value_target(_batch([2.0, 4.0]))
    assert target.tolist() == pytest.approx([-3.25, -4.6])
    assert info["hcg/neighbour_fraction"].item() == 0.5
    assert info["hcg/replaced_fraction"].item() == 0.5


def test_bound_switch_off_and_cache():
    loss = _loss(eps2=3.0, lipschitz=2.0, use_bound=False)
    target, info = loss.value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-2.8])
    assert info["hcg/unfamiliar_fraction"].item() == 1.0  # still measured
    q_pi, q_a = loss.neighbour_values(torch.tensor([0, 1]))
    assert q_pi.tolist() == [-2.5, -1.5] and q_a.tolist() == [-1.5, -2.5]
    cached = loss.value_estimator.cached
    assert bool(cached[:2].all()) and not bool(cached[2])
    q_pi, q_a = loss.neighbour_values(torch.tensor([2]), with_action=False)
    assert q_pi.tolist() == [4.0] and q_a is None  # Q' = -s at pi = 0 for P3 s=-4
    assert loss.value_estimator.cached.all() and not loss.value_estimator.cached_action[2]
    loss.invalidate_cache()
    loss.neighbour_values(torch.tensor([2]))
    cached = loss.value_estimator.cached
    assert bool(cached[2]) and not bool(cached[0])


def test_target_is_clipped_after_bound():
    # s=2 with a huge L: bound = max(-1.5 - 100*0.5, ...) = -51.5 -> -1 + 0.9 * -51.5 < -10 -> clipped to -10
    loss = _loss(eps2=3.0, lipschitz=100.0)
    target, _ = loss.value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-1.0 / (1 - GAMMA)])


def test_validity_of_indexed_points():
    loss = _loss(eps2=3.0, lipschitz=2.0)
    pts = loss.index.index.payload
    # P1 vs P2: d = 1 + 0.2 > eps1, so each has no neighbour but itself (excluded): not valid
    assert loss.validity(pts, exclude=torch.arange(3)).tolist() == [False, False, False]
    loss.eps2 = 0.0
    q = _batch([2.0])["next"]
    assert loss.validity(q).tolist() == [True]  # F = 2 > 0 with two neighbours


class MLPCritic(nn.Module):
    """Q = MLP([s, g, ag, a]): matmuls, which autocast runs in bf16."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.mlp = nn.Sequential(nn.Linear(4, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 1))

    def forward(self, obs, dg, ag, a):
        return self.mlp(torch.cat([obs, dg, ag, a], -1))


def test_bf16_neighbours_close_to_fp32():
    loss = _loss(eps2=3.0, lipschitz=2.0)
    keys = ["observation", "desired_goal", "achieved_goal", "action"]
    mlp = HCGDDPGLoss(loss.actor_network, TensorDictModule(MLPCritic(), in_keys=keys, out_keys=["state_action_value"]),
                      loss.index, gamma=GAMMA, lipschitz=2.0, eps2=3.0, action_l2=0.0)
    g = torch.Generator().manual_seed(1)
    pts = TensorDict({k: torch.randn(256, 1, generator=g) for k in keys}, [256])
    fp32_pi, fp32_a = mlp.target_values(pts)
    mlp.neighbour_dtype = torch.bfloat16
    bf16_pi, bf16_a = mlp.target_values(pts)
    assert bf16_pi.dtype == torch.float32  # values come back in fp32
    # autocast acted (bf16 matmuls round differently) and stays within bf16's ~3 digits
    assert not torch.equal(fp32_pi, bf16_pi) and not torch.equal(fp32_a, bf16_a)
    scale = fp32_a.abs().max()
    assert (fp32_pi - bf16_pi).abs().max() < 0.02 * scale + 0.01
    assert (fp32_a - bf16_a).abs().max() < 0.02 * scale + 0.01
    # the Eq. 6 target of the loss itself: the same replaced set here, values within the same tolerance
    loss.neighbour_dtype = torch.bfloat16
    loss.invalidate_cache()
    bf16_target = loss.value_target(_batch([2.0, 1.8, 2.2]))[0]
    loss.neighbour_dtype = torch.float32
    loss.invalidate_cache()
    torch.testing.assert_close(bf16_target, loss.value_target(_batch([2.0, 1.8, 2.2]))[0], atol=0.05, rtol=0)


def test_bad_hyperparameters():
    with pytest.raises(ValueError, match="lipschitz"):
        _loss(eps2=1.0, lipschitz=-1.0)
    with pytest.raises(ValueError, match="eps2"):
        _loss(eps2=-1.0, lipschitz=1.0)


@pytest.mark.parametrize(
    "avx512_bf16, amx, expected",
    [(False, False, torch.float32), (True, False, torch.bfloat16), (False, True, torch.bfloat16)],
)
def test_auto_neighbour_dtype_follows_the_cpu(monkeypatch, avx512_bf16, amx, expected):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    assert native_bf16() is (expected is torch.bfloat16)
    assert resolve_neighbour_dtype("auto") is expected
    # explicit choices are taken as they are, whatever the CPU
    assert resolve_neighbour_dtype("bfloat16") is torch.bfloat16
    assert resolve_neighbour_dtype("float32") is torch.float32


def test_auto_neighbour_dtype_without_the_cpu_checks(monkeypatch):
    # a torch without the private checks: fp32, never an AttributeError
    monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported", raising=False)
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    assert resolve_neighbour_dtype("auto") is torch.float32


def test_unknown_neighbour_dtype_names_the_value():
    with pytest.raises(ValueError, match=r"neighbour_dtype='fp16' is unknown; expected one of \['auto'"):
        resolve_neighbour_dtype("fp16")


def test_lipschitz_familiarity_flags_only_a_broken_eq5():
    # next state s=2, g~=0, Q'(s, pi) = -2; neighbours P1 (d 0.5, Q'(P1, pi) = -2.5) and
    # P2 (d 0.7, Q'(P2, pi) = -1.5): |dQ| = 0.5 and 0.5.
    # L = 2: allowed 2*0.5 = 1.0 and 2*0.7 = 1.4 -> Eq. 5 holds: familiar, usual target -2.8,
    # although the threshold rule with eps2 = 3 (F = 2 <= 3) calls it unfamiliar (test above: -3.25)
    target, info = _loss(eps2=3.0, lipschitz=2.0, familiarity="lipschitz").value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-2.8])
    assert info["hcg/replaced_fraction"].item() == 0.0 and info["hcg/unfamiliar_fraction"].item() == 0.0
    # L = 0.5: allowed 0.25 and 0.35 < 0.5 -> broken: the bound max(-1.5 - 0.25, -2.5 - 0.35) = -1.75
    target, info = _loss(eps2=3.0, lipschitz=0.5, familiarity="lipschitz").value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-1 + GAMMA * -1.75])
    assert info["hcg/replaced_fraction"].item() == 1.0


def test_min_neighbours_keeps_the_usual_target_with_too_few():
    # s=2 has 2 neighbours (P1, P2): with min_neighbours=3 the bound does not apply
    target, info = _loss(eps2=3.0, lipschitz=2.0, min_neighbours=3).value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-2.8])
    assert info["hcg/replaced_fraction"].item() == 0.0
    target, _ = _loss(eps2=3.0, lipschitz=2.0, min_neighbours=2).value_target(_batch([2.0]))
    assert target.tolist() == pytest.approx([-3.25])
    # validity needs as many: the query with 2 neighbours is valid at 2, not at 3
    for k, valid in ((2, True), (3, False)):
        loss = _loss(eps2=0.0, lipschitz=2.0, min_neighbours=k)
        assert loss.validity(_batch([2.0])["next"]).tolist() == [valid]


def test_bad_familiarity_settings():
    with pytest.raises(ValueError, match="familiarity must be one of"):
        _loss(eps2=1.0, lipschitz=1.0, familiarity="lipshitz")
    with pytest.raises(ValueError, match="min_neighbours must be an integer >= 1, got 0"):
        _loss(eps2=1.0, lipschitz=1.0, min_neighbours=0)


def test_the_eq6_target_is_the_loss_s_value_estimator():
    from torchrl.objectives import ValueEstimators

    from torchrl_hcg.objectives import HCGValueEstimator

    loss = _loss(eps2=3.0, lipschitz=2.0)
    est = loss.value_estimator
    assert isinstance(est, HCGValueEstimator) and est.index is loss.index and loss.hcg_estimator is est
    td = _batch([2.0, 4.0])
    q_next = torch.tensor([[-2.0], [-4.0]])  # Q'(s', pi'(s')) of the two next states
    assert est.value_estimate(td, next_value=q_next).squeeze(-1).tolist() == pytest.approx([-3.25, -4.6])
    assert est.diagnostics()["hcg/replaced_fraction"].item() == 0.5
    # the settings live on the estimator; the loss reads and writes them there
    loss.eps2 = 1.0
    assert est.eps2 == 1.0 and loss.value_target(_batch([2.0]))[0].tolist() == pytest.approx([-2.8])
    loss.eps2 = 3.0
    # a new gamma rebuilds the estimator with the same HCG settings
    loss.make_value_estimator(gamma=0.8)
    assert loss.value_estimator is not est and loss.eps2 == 3.0 and loss.lipschitz == 2.0 and loss.gamma == 0.8
    assert loss.value_target(_batch([2.0]))[0].tolist() == pytest.approx([-1 + 0.8 * -2.5])
    # another estimator makes it a plain (here unclipped) TD(0) loss; the HCG settings are then refused
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    assert loss.value_target(_batch([2.0]))[0].tolist() == pytest.approx([-2.8])
    with pytest.raises(TypeError, match="not an HCGValueEstimator"):
        loss.eps2 = 1.0
    loss.invalidate_cache()  # a no-op, so HCGUpdater still drives the loss
    batch = _batch([2.0])
    assert loss.prefetch(batch) is batch and ("next", "neighbours") not in batch.keys(True)  # and the trainer
    loss.make_value_estimator()
    assert isinstance(loss.value_estimator, HCGValueEstimator) and loss.eps2 == 3.0


def test_hcg_estimator_state_dict_is_only_gamma():
    # checkpoints keep their keys: the estimator holds no tensor state but TorchRL's gamma buffer
    loss = _loss(eps2=3.0, lipschitz=2.0)
    loss.value_target(_batch([2.0]))
    assert [k for k in loss.state_dict() if k.startswith("_value_estimator")] == ["_value_estimator.gamma"]


def _carry(loss, batch, index, distance):
    """Gives ``batch`` neighbours of its next states to carry, stamped as current."""
    carried = loss.index.stamped_query(batch["next"])
    n = carried["index"].shape[-1]
    carried["index"] = torch.tensor([index + [-1] * (n - len(index))])
    carried["distance"] = torch.tensor([distance + [float("inf")] * (n - len(distance))])
    carried["mask"] = carried["index"] >= 0
    batch["next", "neighbours"] = carried
    return batch


def test_the_estimator_reads_current_carried_neighbours_and_searches_past_stale_ones():
    # s=2 carrying P2 alone (d=0.7): F = 1/|-2 - -1.5| = 2 <= 3, bound = Q(P2, a2) - L d2 = -2.5 - 1.4 = -3.9,
    # target = -1 + 0.9 * -3.9 = -4.51; the search itself finds P1 and P2: -3.25 (test above)
    loss = _loss(eps2=3.0, lipschitz=2.0)
    batch = _carry(loss, _batch([2.0]), [1], [0.7])
    assert loss.value_target(batch)[0].tolist() == pytest.approx([-4.51])
    loss.index.version += 1  # another build: the carried result is stale
    assert loss.value_target(batch)[0].tolist() == pytest.approx([-3.25])
    loss = _loss(eps2=3.0, lipschitz=2.0)
    loss.value_estimator.set_keys(neighbours="nb", reward="reward")  # its own key and TD0's are accepted
    with pytest.raises(KeyError, match="not an accepted"):
        loss.value_estimator.set_keys(neighbour="nb")
    batch = _carry(loss, _batch([2.0]), [1], [0.7])
    assert loss.value_target(batch)[0].tolist() == pytest.approx([-3.25])  # carried under another key
    batch["next", "nb"] = batch["next", "neighbours"]
    assert loss.value_target(batch)[0].tolist() == pytest.approx([-4.51])


@pytest.mark.parametrize("bound_values", ["unfamiliar", "all"])
def test_prefetch_searches_once_and_fills_the_value_cache(bound_values):
    loss = _loss(eps2=3.0, lipschitz=2.0, bound_values=bound_values)
    block = _batch([2.0, 2.2, -4.1])  # neighbours P1+P2, P1+P2 (d 0.3, 0.9), P3
    calls = []
    query = loss.index.query
    loss.index.query = lambda *a, **k: calls.append(1) or query(*a, **k)
    assert loss.prefetch(block) is block and len(calls) == 1
    carried = block["next", "neighbours"]
    assert loss.index.is_current(carried) and carried["mask"].sum(-1).tolist() == [2, 2, 1]
    # every neighbour's Q'(s^i, g^i, pi'): P1 -2.5, P2 -1.5, P3 4 (Q' = -s at pi = 0), one call
    assert loss.value_estimator.cached.tolist() == [True, True, True]
    assert loss.value_estimator.cached_action.tolist() == [bound_values == "all"] * 3
    targets = [loss.value_target(block[i:i + 1])[0].item() for i in range(3)]
    assert len(calls) == 1  # the steps read the block's neighbours
    loss.invalidate_cache()
    fresh = [loss.value_target(block[i:i + 1].exclude(("next", "neighbours")))[0].item() for i in range(3)]
    assert targets == pytest.approx(fresh) and targets[0] == pytest.approx(-3.25)
