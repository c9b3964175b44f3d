import pytest
import torch
from helpers import coded_episodes, l2_reward
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_hcg.data import HERRelabel, HERSampler, make_episode_buffer

T = 10


def _buffer(strategy="future", capacity_eps=8, seed=0, storage="tensor", tmp_path=None, replay_k=4):
    sampler = HERSampler(strategy, replay_k=replay_k)
    rb = make_episode_buffer(
        capacity=capacity_eps * T,
        horizon=T,
        sampler=sampler,
        batch_size=4096,
        generator=torch.Generator().manual_seed(seed),
        storage=storage,
        scratch_dir=tmp_path,
    )
    return rb, sampler


def _draw(rb, n=4096):
    b = rb.sample(n)
    ep_id = b["observation"][:, 0]
    t = b["observation"][:, 1].long()
    return b, ep_id, t


@pytest.mark.parametrize("storage", ["tensor", "memmap"])
def test_future_goals_same_episode_inside_window(storage, tmp_path):
    rb, _ = _buffer(storage=storage, tmp_path=tmp_path)
    rb.extend(coded_episodes(range(5), T))
    b, ep_id, t = _draw(rb)
    goal = b["her_goal"]
    assert torch.equal(goal[:, 0], ep_id)  # same episode, always
    t_goal = goal[:, 1].long()  # goal = ag_{t'+1}, t' in [t, T-1]  ->  t_goal in [t+1, T]
    assert bool((t_goal >= t + 1).all()) and bool((t_goal <= T).all())


def test_future_offsets_uniform():
    rb, _ = _buffer()
    rb.extend(coded_episodes(range(5), T))
    counts = torch.zeros(T + 1)
    n_t0 = 0
    for _ in range(10):
        b, _, t = _draw(rb)
        sel = t == 0
        n_t0 += int(sel.sum())
        counts += torch.bincount(b["her_goal"][sel, 1].long(), minlength=T + 1).float()
    # from t = 0 the goal index t'+1 is uniform over 1..T
    freq = counts[1:] / n_t0
    assert counts[0] == 0
    assert torch.allclose(freq, torch.full((T,), 1.0 / T), atol=0.03)


def test_relabel_ratio():
    rb, sampler = _buffer(replay_k=4)
    rb.extend(coded_episodes(range(5), T))
    masks = torch.cat([_draw(rb)[0]["her_mask"] for _ in range(5)])
    assert sampler.relabel_prob == pytest.approx(0.8)
    # 20480 Bernoulli(0.8) draws: std 0.0028
    assert masks.float().mean().item() == pytest.approx(0.8, abs=0.015)
    # random positions in the batch: both halves relabelled at the same rate
    half = masks.view(5, -1)[:, :2048].float().mean(), masks.view(5, -1)[:, 2048:].float().mean()
    assert abs(half[0] - half[1]) < 0.03


def test_final_and_episode_strategies():
    for strategy in ("final", "episode"):
        rb, _ = _buffer(strategy)
        rb.extend(coded_episodes(range(3), T))
        b, ep_id, _ = _draw(rb)
        assert torch.equal(b["her_goal"][:, 0], ep_id)
        if strategy == "final":
            assert bool((b["her_goal"][:, 1] == T).all())
        else:
            assert set(b["her_goal"][:, 1].long().unique().tolist()) == set(range(1, T + 1))


def test_transitions_are_uniform_over_stored_episodes_and_steps():
    # 5 episodes of T = 10 in a buffer of 8: 4096 draws, each episode 1/5, each step 1/10
    # (binomial sd 0.006 and 0.005: +-0.03 is 5 sd and more)
    rb, _ = _buffer()
    rb.extend(coded_episodes(range(5), T))
    _, ep_id, t = _draw(rb)
    assert torch.allclose(torch.bincount(ep_id.long(), minlength=5).double() / 4096, torch.full((5,), 0.2,
                          dtype=torch.float64), atol=0.03)
    assert torch.allclose(torch.bincount(t, minlength=T).double() / 4096, torch.full((T,), 0.1,
                          dtype=torch.float64), atol=0.03)
    # after wrap-around (10 episodes through 4 rows) the 4 that are left share the draws
    rb, _ = _buffer(capacity_eps=4)
    for start in range(0, 10, 2):
        rb.extend(coded_episodes([start, start + 1], T))
    _, ep_id, _ = _draw(rb)
    freq = torch.bincount(ep_id.long(), minlength=10).double() / 4096
    assert bool((freq[:6] == 0).all()) and torch.allclose(freq[6:], torch.full((4,), 0.25, dtype=torch.float64),
                                                          atol=0.03)


def test_random_strategy_crosses_episodes():
    rb, _ = _buffer("random")
    rb.extend(coded_episodes(range(4), T))
    b, ep_id, _ = _draw(rb)
    goal_ep = b["her_goal"][:, 0].long()
    assert bool((goal_ep != ep_id).any())
    # the goal's episode is uniform over the 4 stored ones whatever the row's (never an unfilled row),
    # and its step any of 1..T
    for row_ep in range(4):
        sel = ep_id.long() == row_ep
        freq = torch.bincount(goal_ep[sel], minlength=4).double() / int(sel.sum())
        assert freq.numel() == 4 and torch.allclose(freq, torch.full((4,), 0.25, dtype=torch.float64), atol=0.06)
    assert set(b["her_goal"][:, 1].long().unique().tolist()) == set(range(1, T + 1))


def test_wraparound_evicts_whole_episodes():
    rb, _ = _buffer(capacity_eps=4)
    for start in range(0, 10, 2):  # ten episodes in writes of two (e.g. two envs)
        rb.extend(coded_episodes([start, start + 1], T))
    stored = rb.storage._storage["observation"][:, 0, 0].tolist()
    # capacity 4 rows: the last write (8, 9) overwrote rows 0, 1; rows 2, 3 hold 6, 7
    assert stored == [8.0, 9.0, 6.0, 7.0]
    for _ in range(3):
        b, ep_id, t = _draw(rb)
        assert set(ep_id.long().tolist()) <= {6, 7, 8, 9}
        assert torch.equal(b["her_goal"][:, 0], ep_id)
        # each row is one whole episode: time steps 0..T-1 in order
        assert torch.equal(b["observation"][:, 1], b["index"][:, 1].float())


def test_seeded_buffer_is_deterministic():
    batches = []
    for seed in (3, 3, 4):
        rb, _ = _buffer(seed=seed)
        rb.extend(coded_episodes(range(5), T))
        batches.append(rb.sample(64))
    assert torch.equal(batches[0]["index"], batches[1]["index"])
    assert torch.equal(batches[0]["her_goal"], batches[1]["her_goal"])
    assert torch.equal(batches[0]["her_mask"], batches[1]["her_mask"])
    assert not torch.equal(batches[0]["index"], batches[2]["index"])


def test_own_generator_makes_draws_reproducible_outside_a_buffer():
    draws = []
    for seed in (5, 5, 6):
        torch.manual_seed(123)  # the global generator must not matter
        sampler = HERSampler("future", generator=torch.Generator().manual_seed(seed))
        ep, t = sampler.draw_transitions(7, T, 256)
        draws.append((ep, t, sampler.draw_goal_times(ep, t, 7, T)[1]))
    assert all(torch.equal(a, b) for a, b in zip(draws[0], draws[1]))
    assert not torch.equal(draws[0][2], draws[2][2])


def test_bad_inputs():
    with pytest.raises(ValueError, match="strategy must be one of"):
        HERSampler("futur")
    with pytest.raises(ValueError, match="replay_k"):
        HERSampler(replay_k=-1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=HERSampler(), batch_size=4)
    rb.extend(coded_episodes(range(2), T).reshape(-1))
    with pytest.raises(ValueError, match="ndim=2"):
        rb.sample()
    empty, _ = _buffer()
    with pytest.raises(RuntimeError, match="empty"):
        empty.sample(4)
    with pytest.raises(ValueError, match="capacity"):
        make_episode_buffer(capacity=5, horizon=10)
    with pytest.raises(ValueError, match="storage must be"):
        make_episode_buffer(capacity=50, horizon=10, storage="disk")


def test_relabel_transform_rewrites_goal_and_reward():
    sampler = HERSampler("future")
    reward = l2_reward(0.5)
    rb = make_episode_buffer(
        capacity=10 * T, horizon=T, sampler=sampler, batch_size=512,
        transform=HERRelabel(reward, sampler=sampler), generator=torch.Generator().manual_seed(0),
    )
    rb.extend(coded_episodes(range(5), T))
    b = rb.sample()
    m = b["her_mask"]
    assert m.any() and (~m).any()
    assert torch.equal(b["desired_goal"][m], b["her_goal"][m])
    assert bool((b["desired_goal"][~m] == -100).all())  # original goals kept
    assert torch.equal(b["desired_goal"], b["next", "desired_goal"])
    assert torch.equal(b["next", "reward"], reward(b["next", "achieved_goal"], b["desired_goal"]))
    # the goal ag_{t+1} itself (t' = t) is reached: reward 0 exactly there
    hit = m & (b["her_goal"][:, 1] == b["next", "achieved_goal"][:, 1])
    assert hit.any() and bool((b["next", "reward"][hit] == 0).all())
    assert bool((b["next", "reward"][~m] == -1).all())


def test_relabel_works_on_sampled_batch_and_checks_rows():
    sampler = HERSampler("future")
    rb = make_episode_buffer(capacity=10 * T, horizon=T, sampler=sampler, batch_size=32)
    rb.extend(coded_episodes(range(3), T))
    relabel = HERRelabel(l2_reward(), sampler=None)
    b = relabel(rb.sample())
    assert torch.equal(b["desired_goal"][b["her_mask"]], b["her_goal"][b["her_mask"]])
    with pytest.raises(RuntimeError, match="no hindsight goals"):
        relabel(coded_episodes(range(1), T)[0])
    bad = coded_episodes(range(2), T)
    bad["next", "done"][1, 3] = True
    guarded = make_episode_buffer(
        capacity=10 * T, horizon=T, sampler=sampler, transform=HERRelabel(l2_reward(), sampler=sampler)
    )
    with pytest.raises(ValueError, match=r"Rows \[1\] are not single episodes"):
        guarded.extend(bad)


def test_relabel_episodes_for_normaliser():
    sampler = HERSampler("future", replay_k=1e9)  # relabel (almost) all
    sampler._rng = torch.Generator().manual_seed(0)
    eps = coded_episodes([7, 8], T)
    out = sampler.relabel_episodes(eps, 1000)
    assert out.shape == torch.Size([1000])
    assert torch.equal(out["desired_goal"][:, 0], out["observation"][:, 0])
    assert bool((out["desired_goal"][:, 1] >= out["observation"][:, 1] + 1).all())


def test_large_fetch_sized_buffer_samples_without_copy():
    rb, _ = _buffer(capacity_eps=20_000)  # 200k transitions here; the 1e6 case is in benchmarks
    rb.extend(coded_episodes(range(64), T))
    before = rb.storage._storage["observation"].data_ptr()
    b = rb.sample(256)
    assert rb.storage._storage["observation"].data_ptr() == before
    assert b["observation"].data_ptr() != before


def _coded_with_goals(ids):
    """coded_episodes whose desired goal is (1000 + episode id, 500 + t): an actual goal is told
    from a future achieved goal (episode id, t' + 1) and its source transition read off it."""
    eps = coded_episodes(ids, T)
    goal = eps["desired_goal"]
    goal[..., 0] = 1000 + torch.as_tensor(ids, dtype=torch.float32)[:, None]
    goal[..., 1] = 500 + torch.arange(T, dtype=torch.float32)
    eps["next", "desired_goal"] = goal.clone()
    return eps


def test_actual_fraction_zero_draws_exactly_plain_her():
    plain, _ = _buffer(seed=3)
    with_zero = make_episode_buffer(capacity=8 * T, horizon=T, sampler=HERSampler("future", 4, actual_fraction=0.0),
                                    batch_size=4096, generator=torch.Generator().manual_seed(3))
    for rb in (plain, with_zero):
        rb.extend(_coded_with_goals(range(5)))
    for _ in range(3):
        a, b = plain.sample(), with_zero.sample()
        assert torch.equal(a["her_goal"], b["her_goal"]) and torch.equal(a["her_mask"], b["her_mask"])
        assert torch.equal(a["observation"], b["observation"])


@pytest.mark.parametrize("fraction", [0.5, 1.0])
def test_actual_goals_are_stored_desired_goals_in_their_share(fraction):
    """futureactual: a share `fraction` of the hindsight goals is the desired goal of a stored
    transition (any episode, any step, uniformly), the rest the usual future goals."""
    sampler = HERSampler("future", replay_k=4, actual_fraction=fraction)
    rb = make_episode_buffer(capacity=8 * T, horizon=T, sampler=sampler, batch_size=8192,
                             generator=torch.Generator().manual_seed(0))
    rb.extend(_coded_with_goals(range(5)))
    b = rb.sample()
    goal, ep_id, t = b["her_goal"], b["observation"][:, 0], b["observation"][:, 1].long()
    actual = goal[:, 0] >= 1000
    # an actual goal is one of the stored desired goals (episode 0-4, step 0..T-1)
    src_ep, src_t = goal[actual, 0] - 1000, goal[actual, 1] - 500
    assert bool(((src_ep >= 0) & (src_ep <= 4)).all()) and bool(((src_t >= 0) & (src_t <= T - 1)).all())
    # the others are future goals of the transition's own episode
    assert torch.equal(goal[~actual, 0], ep_id[~actual])
    assert bool((goal[~actual, 1].long() >= t[~actual] + 1).all())
    n, share = goal.shape[0], actual.float().mean().item()
    sd = (fraction * (1 - fraction) / n) ** 0.5
    assert abs(share - fraction) <= 5 * sd + 1e-9  # binomial, 5 standard deviations
    if fraction < 1:
        # source transitions uniform over the 5 stored episodes (chi-square-free bound: each 0.2 +- 0.03)
        freq = torch.bincount(src_ep.long(), minlength=5).float() / src_ep.numel()
        assert torch.allclose(freq, torch.full((5,), 0.2), atol=0.03)
    # the relabelled share is still replay_k's: the mask does not depend on the goal source
    assert abs(b["her_mask"].float().mean().item() - 0.8) < 0.03


def test_actual_goals_relabel_with_their_reward_and_feed_the_normaliser():
    sampler = HERSampler("future", replay_k=4, actual_fraction=1.0)
    reward = l2_reward(0.5)
    rb = make_episode_buffer(capacity=8 * T, horizon=T, sampler=sampler, batch_size=512,
                             transform=HERRelabel(reward, sampler=sampler), generator=torch.Generator().manual_seed(1))
    rb.extend(_coded_with_goals(range(4)))
    b = rb.sample()
    m = b["her_mask"]
    assert bool((b["desired_goal"][m, 0] >= 1000).all())  # relabelled rows carry actual goals
    assert torch.equal(b["next", "reward"], reward(b["next", "achieved_goal"], b["desired_goal"]))
    sampler._rng = torch.Generator().manual_seed(0)
    out = sampler.relabel_episodes(_coded_with_goals([7, 8]), 1000)
    from_other = out["desired_goal"][:, 0] != out["observation"][:, 0] + 1000  # the other episode's goal
    assert bool(torch.isin(out["desired_goal"][:, 0], torch.tensor([1007.0, 1008.0])).all())
    assert from_other.any()  # goals of the other episode reach the normaliser's statistics


def test_actual_fraction_checked_and_kept_in_state():
    with pytest.raises(ValueError, match=r"actual_fraction must be in \[0, 1\], got 1.5"):
        HERSampler("future", actual_fraction=1.5)
    state = HERSampler("future", actual_fraction=0.5).state_dict()
    assert state["actual_fraction"] == 0.5
    with pytest.raises(ValueError, match="actual_fraction 0.5, this sampler uses 0.0"):
        HERSampler("future").load_state_dict(state)


def test_actual_warm_up_draws_plain_her_until_the_storage_holds_enough_transitions():
    """mrl's future_warm_up: below ``actual_warm_up`` stored transitions the batches are plain
    HER's bit for bit (nothing extra drawn); from there on those of the warm-up-less sampler."""
    def buffers(seed):
        made = []
        for sampler in (HERSampler("future", 4), HERSampler("future", 4, actual_fraction=0.5, actual_warm_up=5 * T),
                        HERSampler("future", 4, actual_fraction=0.5)):
            made.append(make_episode_buffer(capacity=8 * T, horizon=T, sampler=sampler, batch_size=2048,
                                            generator=torch.Generator().manual_seed(seed)))
        return made

    plain, warm, mixed = buffers(7)
    for rb in (plain, warm, mixed):
        rb.extend(_coded_with_goals(range(4)))  # 4 T transitions < 5 T: still warming up
    a, b = plain.sample(), warm.sample()
    assert torch.equal(a["her_goal"], b["her_goal"]) and torch.equal(a["observation"], b["observation"])
    assert not bool((b["her_goal"][:, 0] >= 1000).any())  # no stored desired goal among them
    plain, warm, mixed = buffers(8)
    for rb in (plain, warm, mixed):
        rb.extend(_coded_with_goals(range(5)))  # exactly 5 T: the warm-up is over
    b, c = warm.sample(), mixed.sample()
    assert torch.equal(b["her_goal"], c["her_goal"]) and torch.equal(b["her_mask"], c["her_mask"])
    assert abs((b["her_goal"][:, 0] >= 1000).float().mean().item() - 0.5) < 0.05
    with pytest.raises(ValueError, match="actual_warm_up must be an int >= 0, got -1"):
        HERSampler("future", actual_warm_up=-1)
    state = HERSampler("future", actual_fraction=0.5, actual_warm_up=25_000).state_dict()
    with pytest.raises(ValueError, match="actual_warm_up 25000, this sampler uses 0"):
        HERSampler("future", actual_fraction=0.5).load_state_dict(state)
