import math

import numpy as np
import pytest
import torch
from helpers import coded_episodes

from torchrl_hcg.data import make_episode_buffer
from torchrl_hcg.data.ebp import EBPSampler, trajectory_energy

T = 10
G = 9.81


def lifted(ids, heights, horizon=T):
    """3-d episodes (x = the episode id) whose object rises linearly to ``heights[i]``:
    z_t = h t / T, at rest in y (so the only motion is the lift)."""
    td = coded_episodes(ids, horizon, goal_dim=3)
    h = torch.as_tensor(heights, dtype=torch.float32)[:, None]
    t = torch.arange(horizon, dtype=torch.float32)
    td["achieved_goal"][..., 1] = 0.0
    td["next", "achieved_goal"][..., 1] = 0.0
    td["achieved_goal"][..., 2] = h * t / horizon
    td["next", "achieved_goal"][..., 2] = h * (t + 1) / horizon
    return td


def lifted_energy(h, horizon=T, clip=0.5):
    # trajectory z = 0, h/T, ..., h (T+1 points); velocity is constant so K_t = ½ (h / T / Δt)²
    # is constant: e_1 = clip(E_1) = clip(g h / T + K), and E_t - E_{t-1} = g h / T for
    # t = 2..T: T - 1 transitions
    e1 = G * h / horizon + 0.5 * (h / horizon / 0.04) ** 2
    return min(e1, clip) + (horizon - 1) * min(G * h / horizon, clip)


def _buffer(sampler, capacity_eps=8, seed=0, batch_size=256):
    return make_episode_buffer(
        capacity=capacity_eps * T, horizon=T, sampler=sampler, batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
    )


def test_trajectory_energy_fetch_by_hand():
    # p0 = 0, p1 = (0.04, 0, 0), p2 = (0.04, 0, 0.04), p3 = p2;  Δt = 0.04, m = 1
    ag = torch.tensor([[[0.0, 0, 0], [0.04, 0, 0], [0.04, 0, 0.04], [0.04, 0, 0.04]]])
    # U = [0, 0, 0.3924, 0.3924] (9.81 * 0.04);  v1 = (1,0,0), v2 = (0,0,1), v3 = 0
    # K1 = 0.5, K2 = 0.5, K3 = 0;  E1 = 0.5, E2 = 0.8924, E3 = 0.3924
    # EBP's transition energies: E1 itself, then the diffs 0.3924, -0.5
    #   -> clip(., 0, 0.5) -> 0.5, 0.3924, 0 -> sum 0.8924
    e = trajectory_energy(ag, family="fetch")
    assert e.shape == (1,) and e.item() == pytest.approx(0.8924, abs=1e-6)
    # without the first term (this library before 22 Dec 2026): 0.3924 + 0
    assert trajectory_energy(ag, family="fetch", include_first=False).item() == pytest.approx(0.3924, abs=1e-6)
    # clip 0.2: 0.2 + 0.2 + 0 (without the first term: 0.2 + 0)
    assert trajectory_energy(ag, family="fetch", clip_energy=0.2).item() == pytest.approx(0.4, abs=1e-6)
    assert trajectory_energy(ag, family="fetch", clip_energy=0.2, include_first=False).item() == pytest.approx(
        0.2, abs=1e-6
    )
    # a fast lift: p2 = (0.04, 0, 0.08): U2 = 0.7848, v2 = (0, 0, 2), K2 = 2, E2 = 2.7848
    fast = ag.clone()
    fast[0, 2:, 2] = 0.08
    # E1 = 0.5 -> 0.5;  diff 2.2848 -> clipped to 0.5;  E3 = 0.7848 < E2 -> 0
    assert trajectory_energy(fast, family="fetch").item() == pytest.approx(1.0, abs=1e-6)
    assert trajectory_energy(fast, family="fetch", include_first=False).item() == pytest.approx(0.5, abs=1e-6)
    # unclipped: E1 + (E2 - E1) + 0 = E2
    assert trajectory_energy(fast, family="fetch", clip_energy=None).item() == pytest.approx(2.7848, abs=1e-5)
    assert trajectory_energy(fast, family="fetch", clip_energy=None, include_first=False).item() == pytest.approx(
        2.2848, abs=1e-5
    )
    # weights: potential only -> U1 = 0, U diffs 0.7848, 0 -> unclipped 0.7848
    assert trajectory_energy(fast, family="fetch", clip_energy=None, w_linear=0.0).item() == pytest.approx(
        0.7848, abs=1e-5
    )
    # a falling object gives no energy (U1 < 0 and negative diffs clipped to 0)
    assert trajectory_energy(fast.flip(1), family="fetch", w_linear=0.0).item() == 0.0
    # two points: only e_1 = K1 = 0.5 (none without the first term)
    assert trajectory_energy(ag[:, :2], family="fetch").item() == pytest.approx(0.5, abs=1e-6)
    assert trajectory_energy(ag[:, :2], family="fetch", include_first=False).item() == 0.0
    assert trajectory_energy(ag[:, :1], family="fetch").item() == 0.0


def test_trajectory_energy_equals_the_ebp_code():
    # the EBP code's store_episode (ruizhaogit/EnergyBasedPrioritization,
    # baselines/her/replay_buffer.py, Fetch branch), restated in numpy
    rng = np.random.default_rng(0)
    ag = np.cumsum(rng.normal(0, 0.01, (6, 51, 3)), axis=1)
    height = ag[:, 1:, 2] - ag[:, :1, 2]
    potential = 9.81 * 1 * height
    kinetic = (0.5 * 1 * (np.diff(ag, axis=1) / 0.04) ** 2).sum(-1)
    total = potential + kinetic
    transition = total.copy()
    transition[:, 1:] = np.diff(total, axis=1)
    expected = np.clip(transition, 0, 0.5).sum(1)
    ours = trajectory_energy(torch.from_numpy(ag), family="fetch", clip_energy=0.5)
    np.testing.assert_allclose(ours.numpy(), expected, rtol=1e-12)
    older = trajectory_energy(torch.from_numpy(ag), family="fetch", clip_energy=0.5, include_first=False)
    np.testing.assert_allclose(older.numpy(), expected - np.clip(total[:, 0], 0, 0.5), rtol=1e-12)


def test_trajectory_energy_hand_by_hand():
    # fixed position, rotation about z: q0 = identity, q1 = 0.04 rad, q2 = 0.12 rad
    def quat_z(angle):
        return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]

    ag = torch.tensor([[[0.1, 0.2, 0.3] + quat_z(0.0), [0.1, 0.2, 0.3] + quat_z(0.04), [0.1, 0.2, 0.3] + quat_z(0.12)]])
    # relative angles 0.04 and 0.08 rad over Δt 0.04: ω1 = 1, ω2 = 2 rad/s
    # R1 = 0.5, R2 = 2 (unit inertia);  U = K = 0;  e1 = 0.5, diff 1.5 -> clip 0.5
    assert trajectory_energy(ag, family="hand").item() == pytest.approx(1.0, abs=1e-5)
    assert trajectory_energy(ag, family="hand", clip_energy=None).item() == pytest.approx(2.0, abs=1e-5)
    assert trajectory_energy(ag, family="hand", include_first=False).item() == pytest.approx(0.5, abs=1e-5)
    # q and -q are the same orientation
    flipped = ag.clone()
    flipped[0, 2, 3:] *= -1
    assert trajectory_energy(flipped, family="hand", clip_energy=None).item() == pytest.approx(2.0, abs=1e-5)
    # the same goals read as "fetch" (position only) have no energy
    assert trajectory_energy(ag, family="fetch").item() == 0.0
    with pytest.raises(ValueError, match="at least 7 components"):
        trajectory_energy(ag[..., :3], family="hand")
    with pytest.raises(ValueError, match=r"shape \[n, L, G\]"):
        trajectory_energy(ag[0], family="hand")


def test_no_energy_family_needs_energy_fn():
    for family in ("fetch_reach", "point_mass", "hand_reach"):
        with pytest.raises(ValueError, match="no EBP energy definition"):
            EBPSampler(family)
        with pytest.raises(ValueError, match="energy_fn"):
            trajectory_energy(torch.zeros(1, 3, 3), family=family)
    with pytest.raises(ValueError, match="Unknown family"):
        EBPSampler("fetchpush")
    with pytest.raises(ValueError, match="family"):
        EBPSampler()
    EBPSampler("point_mass", energy_fn=lambda traj: traj.new_zeros(traj.shape[0]))  # fine


def test_custom_energy_fn():
    shapes = []

    def energy_fn(traj):  # energy = the episode id (component 0 of the coded goals)
        shapes.append(tuple(traj.shape))
        return traj[:, -1, 0]

    sampler = EBPSampler("point_mass", energy_fn=energy_fn, temperature=0.99)  # exponent 1
    rb = _buffer(sampler, batch_size=4096)
    rb.extend(coded_episodes([0, 1, 3], T))
    ep_id = rb.sample()["observation"][:, 0]
    assert shapes == [(3, T + 1, 2)]  # initial achieved goal + T post-step ones
    assert bool((ep_id != 0).all())  # zero energy: never drawn
    # p(1) : p(3) = 1 : 3; 4096 draws, std of the fraction 0.007
    assert (ep_id == 3).float().mean().item() == pytest.approx(0.75, abs=0.03)
    bad = EBPSampler("point_mass", energy_fn=lambda traj: traj[:, :, 0])
    rb = _buffer(bad)
    rb.extend(coded_episodes([0, 1], T))
    with pytest.raises(ValueError, match="one energy per trajectory"):
        rb.sample()


def test_zero_energies_fall_back_to_uniform():
    sampler = EBPSampler("fetch")
    rb = _buffer(sampler, batch_size=4096)
    episodes = coded_episodes(range(4), T, goal_dim=3)
    for key in ("achieved_goal", ("next", "achieved_goal")):  # the object at rest: E = 0
        episodes.get(key)[..., 1] = 0.0
    rb.extend(episodes)
    b = rb.sample()
    assert torch.equal(sampler.energies[:4], torch.zeros(4))
    probs = sampler.episode_probabilities(4)
    assert not torch.isnan(probs).any() and torch.allclose(probs, torch.full((4,), 0.25, dtype=probs.dtype))
    freq = torch.bincount(b["observation"][:, 0].long(), minlength=4).float() / 4096
    assert torch.allclose(freq, torch.full((4,), 0.25), atol=0.03)


def test_higher_energy_drawn_more_often_and_future_goals():
    sampler = EBPSampler("fetch", temperature=0.99)  # exponent 1/(0.99 + 0.01) = 1
    rb = _buffer(sampler, batch_size=4096)
    rb.extend(lifted([0, 1, 2], [0.0, 0.05, 0.15]))
    assert sampler._tree is None  # energies are computed lazily, at the first sample
    b = rb.sample()
    assert sampler._tree is not None  # TorchRL's segment tree is in use
    expected = torch.tensor([0.0, lifted_energy(0.05), lifted_energy(0.15)])  # 0, 0.498, 1.542
    assert torch.allclose(sampler.energies[:3], expected, atol=1e-5)
    ep_id = torch.cat([b["observation"][:, 0], rb.sample()["observation"][:, 0]])
    assert bool((ep_id != 0).all())
    # p(2) = E_2 / (E_1 + E_2); 8192 draws, std 0.005
    p2 = lifted_energy(0.15) / (lifted_energy(0.05) + lifted_energy(0.15))
    assert (ep_id == 2).float().mean().item() == pytest.approx(p2, abs=0.02)
    # t uniform inside the drawn episode, goals from its own future: the goal's height
    # h t' / T tells its step t', which must lie in [t + 1, T]
    t = b["observation"][:, 1].long()
    assert set(t.tolist()) == set(range(T))
    goal = b["her_goal"]
    assert torch.equal(goal[:, 0], b["observation"][:, 0])
    h = torch.tensor([0.0, 0.05, 0.15])[b["observation"][:, 0].long()]
    step = torch.round(goal[:, 2] * T / h).long()
    assert bool((step >= t + 1).all()) and bool((step <= T).all())
    assert b["her_mask"].float().mean().item() == pytest.approx(0.8, abs=0.03)


def test_priorities_fixed_at_storage_time_and_refreshed_on_wraparound():
    calls = []

    def energy_fn(traj):
        calls.append(traj.shape[0])
        return trajectory_energy(traj, family="fetch")

    sampler = EBPSampler(energy_fn=energy_fn)
    rb = _buffer(sampler, capacity_eps=4, batch_size=64)
    rb.extend(lifted([0, 1, 2, 3], [0.05, 0.1, 0.15, 0.2]))
    rb.sample()
    first = sampler.energies[:4].clone()
    assert calls == [4]
    # changing stored data in place does not change a priority: fixed when stored
    rb.storage._storage["next", "achieved_goal"][0, :, 2] = 0.0
    rb.sample()
    assert calls == [4] and torch.equal(sampler.energies[:4], first)
    # two new episodes overwrite rows 0 and 1: only those two are (re)computed
    rb.extend(lifted([4, 5], [0.0, 0.01]))
    b = rb.sample()
    assert calls == [4, 2]
    assert sampler.energies[0].item() == 0.0
    assert sampler.energies[1].item() == pytest.approx(lifted_energy(0.01), abs=1e-5)
    assert torch.equal(sampler.energies[2:4], first[2:4])
    assert 4 not in b["observation"][:, 0].tolist()  # new zero-energy episode


def test_seeded_buffer_is_deterministic():
    batches = []
    for seed in (3, 3, 4):
        rb = _buffer(EBPSampler("fetch"), seed=seed, batch_size=64)
        rb.extend(lifted(range(5), [0.05, 0.1, 0.0, 0.3, 0.02]))
        batches.append(rb.sample())
    for key in ("index", "her_goal", "her_mask"):
        assert torch.equal(batches[0][key], batches[1][key])
    assert not torch.equal(batches[0]["index"], batches[2]["index"])


def test_state_dict_round_trip(tmp_path):
    sampler = EBPSampler("fetch", temperature=0.5)
    rb = _buffer(sampler)
    rb.extend(lifted(range(4), [0.05, 0.1, 0.0, 0.3]))
    rb.sample()
    rb.extend(lifted([9], [0.2]))  # a stale row is kept stale through the round trip
    state = sampler.state_dict()
    restored = EBPSampler("fetch")
    restored.load_state_dict(state)
    assert restored.temperature == 0.5
    assert torch.equal(restored.energies, sampler.energies)
    assert torch.equal(restored._stale, sampler._stale) and bool(restored._stale[4])
    sampler.dumps(tmp_path / "s")
    from_disk = EBPSampler("fetch")
    from_disk.loads(tmp_path / "s")
    assert torch.equal(from_disk.energies, sampler.energies)
    # same generator state -> same draws from the same storage
    draws = []
    for s in (sampler, restored, from_disk):
        s._rng = torch.Generator().manual_seed(7)
        (ep, t), info = s.sample(rb.storage, 128)
        draws.append((ep, t, info["her_goal"]))
    for other in draws[1:]:
        assert all(torch.equal(a, b) for a, b in zip(draws[0], other))
    with pytest.raises(ValueError, match="family"):
        EBPSampler("hand").load_state_dict(state)
