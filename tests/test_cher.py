import itertools
import math

import pytest
import torch
from helpers import coded_episodes, l2_reward

from torchrl_hcg.data import HERRelabel, make_episode_buffer
from torchrl_hcg.data.cher import CHERSampler, facility_location, greedy_select, knn_similarity

T = 10


def brute_force(sim, bias, k):
    return max(
        float(facility_location(sim, bias, torch.tensor(s))) for s in itertools.combinations(range(sim.shape[0]), k)
    )


def episodes(ids):
    """Coded episodes whose stored desired goal (id, T/2) lies among the achieved goals."""
    td = coded_episodes(ids, T)
    td["desired_goal"][..., 0] = td["observation"][..., 0]
    td["desired_goal"][..., 1] = T / 2
    td["next", "desired_goal"] = td["desired_goal"].clone()
    return td


def _buffer(sampler, seed=0, batch_size=32, transform=None):
    return make_episode_buffer(
        capacity=20 * T, horizon=T, sampler=sampler, batch_size=batch_size, transform=transform,
        generator=torch.Generator().manual_seed(seed),
    )


def test_greedy_reaches_brute_force_optimum_on_constructed_case():
    # two clusters {0, 1, 2} (item 1 central) and {3, 4}, and a loner 5 with a penalty
    sim = torch.eye(6)
    for i, j, s in [(0, 1, 0.9), (1, 2, 0.9), (0, 2, 0.5), (3, 4, 0.8)]:
        sim[i, j] = sim[j, i] = s
    bias = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, -0.5])
    # k = 2: {1, 3}: 0.9 + 1 + 0.9 + 1 + 0.8 = 4.6 (5 costs 1 - 0.5 = 0.5 < 1.8 of cluster {3, 4})
    sel = greedy_select(sim, bias, 2)
    assert sorted(sel.tolist()) == [1, 3]
    assert float(facility_location(sim, bias, sel)) == pytest.approx(brute_force(sim, bias, 2)) == pytest.approx(4.6)
    # k = 3: {1, 3, 5}: 4.6 + 1 - 0.5 = 5.1; any other third item adds at most 0.2
    sel = greedy_select(sim, bias, 3)
    assert sorted(sel.tolist()) == [1, 3, 5] and len(set(sel.tolist())) == 3
    assert float(facility_location(sim, bias, sel)) == pytest.approx(brute_force(sim, bias, 3)) == pytest.approx(5.1)


@pytest.mark.parametrize("k", [2, 3])
def test_greedy_within_one_minus_one_over_e_on_random_cases(k):
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        x = torch.rand(6, 2, generator=gen)
        sim = knn_similarity(x, num_neighbours=2)
        bias = torch.zeros(6)  # monotone submodular: the bound holds
        value = float(facility_location(sim, bias, greedy_select(sim, bias, k)))
        opt = brute_force(sim, bias, k)
        assert value <= opt + 1e-6 and value >= (1 - 1 / math.e) * opt - 1e-6


def test_greedy_bias_and_stochastic_variant():
    gen = torch.Generator().manual_seed(1)
    sim = knn_similarity(torch.rand(40, 3, generator=gen), 5)
    # a dominant modular term: the k largest biases are chosen
    bias = -100.0 * torch.randperm(40, generator=gen).float()  # gaps of 100 > any coverage gain (<= 40)
    assert set(greedy_select(sim, bias, 5).tolist()) == set(bias.topk(5).indices.tolist())
    plain = greedy_select(sim, torch.zeros(40), 8)
    # epsilon so small that each random subset holds every item left: the plain greedy
    assert torch.equal(greedy_select(sim, torch.zeros(40), 8, stochastic=True, epsilon=1e-9), plain)
    a = greedy_select(sim, torch.zeros(40), 8, stochastic=True, generator=torch.Generator().manual_seed(5))
    b = greedy_select(sim, torch.zeros(40), 8, stochastic=True, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.unique().numel() == 8
    with pytest.raises(ValueError, match="k must be in"):
        greedy_select(sim, torch.zeros(40), 41)
    with pytest.raises(ValueError, match=r"gain_bias must have shape \[40\]"):
        greedy_select(sim, torch.zeros(4), 2)
    with pytest.raises(ValueError, match="square"):
        greedy_select(sim[:3], torch.zeros(3), 2)


def test_knn_similarity():
    x = torch.tensor([[0.0], [1.0], [3.0], [100.0]])
    sim = knn_similarity(x, num_neighbours=1)
    # edges 0-1 (d 1), 1-0 (1), 2-1 (2), 3-2 (97): mean d = 25.25
    assert torch.equal(sim.diagonal(), torch.ones(4)) and torch.equal(sim, sim.T)
    assert sim[0, 2] == 0 and sim[0, 3] == 0
    assert sim[0, 1].item() == pytest.approx(math.exp(-1 / 25.25**2))
    assert sim[2, 3].item() == pytest.approx(math.exp(-(97**2) / 25.25**2))
    assert torch.equal(knn_similarity(torch.zeros(3, 2)), torch.ones(3, 3))  # identical goals


def test_lambda_schedule_counts_sample_calls(tmp_path):
    sampler = CHERSampler()
    rb = _buffer(sampler, batch_size=16)
    rb.extend(episodes(range(4)))
    assert sampler.current_lambda == 1.0
    for _ in range(5):
        rb.sample()
    assert sampler.learning_step == 5
    assert sampler.last_lambda == pytest.approx(1.0001**4)  # the 5th call used step 4
    assert sampler.current_lambda == pytest.approx(1.0001**5)
    sampler.learning_step = 20_000
    assert sampler.current_lambda == pytest.approx(math.exp(20_000 * math.log1p(1e-4)))  # about 7.39
    restored = CHERSampler()
    restored.load_state_dict(sampler.state_dict())
    assert restored.learning_step == 20_000
    sampler.dumps(tmp_path / "s")
    from_disk = CHERSampler()
    from_disk.loads(tmp_path / "s")
    assert from_disk.learning_step == 20_000 and from_disk.current_lambda == pytest.approx(sampler.current_lambda)


@pytest.mark.parametrize("stochastic", [True, False])
def test_batch_size_goals_and_mask(stochastic):
    sampler = CHERSampler(stochastic=stochastic)
    rb = _buffer(sampler, batch_size=100, transform=HERRelabel(l2_reward(), sampler=sampler))
    rb.extend(episodes(range(6)))
    b = rb.sample()
    assert b.shape == torch.Size([100]) and sampler.last_num_candidates == 200  # 128 : 64
    ep_id, t = b["observation"][:, 0], b["observation"][:, 1]
    assert b["index"][:, 0].unique().numel() > 1
    m = b["her_mask"]
    assert m.any() and (~m).any()
    # relabelled: a future achieved goal of the same episode
    assert torch.equal(b["her_goal"][:, 0], ep_id)
    assert bool((b["her_goal"][:, 1] >= t + 1).all()) and bool((b["her_goal"][:, 1] <= T).all())
    assert torch.equal(b["desired_goal"][m], b["her_goal"][m])
    # not relabelled: the stored goal is kept
    assert bool((b["desired_goal"][~m, 1] == T / 2).all())
    odd = CHERSampler(num_candidates=96, num_selected=64)
    rb = _buffer(odd, batch_size=33)
    rb.extend(episodes(range(3)))
    assert rb.sample()["her_goal"].shape == (33, 2) and odd.last_num_candidates == 50  # ceil(49.5)
    with pytest.raises(ValueError, match="num_selected"):
        CHERSampler(num_candidates=32, num_selected=64)


def test_selection_prefers_goals_close_to_achieved():
    sampler = CHERSampler(lambda_growth=1.0, stochastic=False)  # λ doubles every call
    rb = _buffer(sampler, batch_size=64)
    rb.extend(episodes(range(6)))
    rb.sample()
    sampler.learning_step = 10  # λ = 1024: proximity dominates
    rb.sample()
    stats = sampler.diagnostics()
    assert stats["cher/lambda"] == 1024
    assert stats["cher/proximity_selected"] < stats["cher/proximity_candidates"]


def test_seeded_buffer_is_deterministic():
    batches = []
    for seed in (3, 3, 4):
        rb = _buffer(CHERSampler(), seed=seed, batch_size=32)
        rb.extend(episodes(range(5)))
        batches.append(rb.sample())
    for key in ("index", "her_goal", "her_mask"):
        assert torch.equal(batches[0][key], batches[1][key])
    assert not torch.equal(batches[0]["index"], batches[2]["index"])


def test_batched_greedy_equals_one_problem_at_a_time():
    g = torch.Generator().manual_seed(3)
    goals = torch.rand(5, 40, 3, generator=g)
    sim = knn_similarity(goals, 5)
    bias = -torch.rand(5, 40, generator=g)
    together = greedy_select(sim, bias, 12)
    for i in range(5):
        assert torch.equal(knn_similarity(goals[i], 5), sim[i])
        assert torch.equal(greedy_select(sim[i], bias[i], 12), together[i])


@pytest.mark.parametrize("grouped, candidates", [(True, 4 * 128), (False, 512)])
def test_groups_of_cher_size_or_one_selection(grouped, candidates):
    sampler = CHERSampler(grouped=grouped)
    assert sampler.groups_for(256) == ((4, 64, 128) if grouped else (1, 256, 512))
    rb = _buffer(sampler, batch_size=256)
    rb.extend(episodes(range(6)))
    b = rb.sample()
    assert b.shape == (256,) and sampler.last_num_candidates == candidates
    # a large batch stays linear in memory when grouped (2B x 2B floats otherwise)
    if grouped:
        big = rb.sample(20_000)
        assert big.shape == (20_000,) and sampler.last_num_candidates == 313 * 128


def test_directed_graph_of_the_cher_code():
    # the CHER code: each goal's one nearest neighbour covers it, nothing covers itself
    x = torch.tensor([[0.0], [1.0], [3.0], [100.0]])
    sim = knn_similarity(x, num_neighbours=1, symmetric=False, self_similarity=False)
    # nearest neighbours 0->1 (d 1), 1->0 (1), 2->1 (2), 3->2 (97): mean d = 25.25
    s = lambda d: math.exp(-(d**2) / 25.25**2)  # noqa: E731
    expected = torch.zeros(4, 4)
    expected[1, 0], expected[0, 1], expected[1, 2], expected[2, 3] = s(1), s(1), s(2), s(97)
    assert torch.allclose(sim, expected)
    # F({1}) covers goals 0 and 2 (1 covers neither itself nor 3); F({1, 2}) adds 3
    assert float(facility_location(sim, torch.zeros(4), torch.tensor([1]))) == pytest.approx(s(1) + s(2))
    assert float(facility_location(sim, torch.zeros(4), torch.tensor([1, 2]))) == pytest.approx(s(1) + s(2) + s(97))
    # the symmetrised graph with self edges is the default
    assert torch.equal(knn_similarity(x, 1), torch.maximum(torch.maximum(sim, sim.T), torch.eye(4)))
    # greedy on the directed graph: brute-force optimum on a small random case (monotone)
    gen = torch.Generator().manual_seed(2)
    for _ in range(10):
        d = knn_similarity(torch.rand(6, 2, generator=gen), 1, symmetric=False, self_similarity=False)
        value = float(facility_location(d, torch.zeros(6), greedy_select(d, torch.zeros(6), 2)))
        assert (1 - 1 / math.e) * brute_force(d, torch.zeros(6), 2) - 1e-6 <= value


def test_subset_size_sets_the_items_per_greedy_step():
    gen = torch.Generator().manual_seed(1)
    sim = knn_similarity(torch.rand(40, 3, generator=gen), 5)
    bias = -100.0 * torch.randperm(40, generator=gen).float()
    top = set(bias.topk(5).indices.tolist())

    def pick(b, size, seed=5):
        return greedy_select(sim, b, 5, stochastic=True, subset_size=size,
                             generator=torch.Generator().manual_seed(seed))

    # one item per step: the random order alone, whatever the objective
    assert torch.equal(pick(bias, 1), pick(torch.zeros(40), 1))
    assert set(pick(bias, 1).tolist()) != top
    # a subset as large as the ground set: the plain greedy, which takes the 5 largest biases
    assert set(pick(bias, 40).tolist()) == top
    # three per step (the CHER code): each pick is the best of its three
    assert bias[pick(bias, 3)].mean() > bias[pick(bias, 1)].mean()
    with pytest.raises(ValueError, match="subset_size must be >= 1"):
        pick(bias, 0)


def test_cher_code_selection_options():
    sampler = CHERSampler(num_neighbours=1, symmetric=False, self_similarity=False, subset_size=3)
    assert "subset_size=3" in repr(sampler) and "symmetric=False" in repr(sampler)
    rb = _buffer(sampler, batch_size=64, transform=HERRelabel(l2_reward(), sampler=sampler))
    rb.extend(episodes(range(6)))
    b = rb.sample()
    assert b.shape == (64,) and b["index"][:, 0].unique().numel() > 1
    sampler.learning_step = 100_000  # λ = e^10: proximity dominates even with 3 items per step
    rb.sample()
    stats = sampler.diagnostics()
    assert stats["cher/proximity_selected"] < stats["cher/proximity_candidates"]
    with pytest.raises(ValueError, match="subset_size"):
        CHERSampler(subset_size=0)


def test_lambda_restarts_every_epoch_as_the_cher_code():
    import torch
    from tensordict import TensorDict

    from torchrl_hcg.data import make_episode_buffer

    sampler = CHERSampler(num_candidates=16, num_selected=8, lambda_growth=0.5, lambda_reset_every=3)
    rb = make_episode_buffer(capacity=100, horizon=5, sampler=sampler, batch_size=8,
                             generator=torch.Generator().manual_seed(0))
    ag = torch.rand(4, 5, 2)
    rb.extend(TensorDict({"achieved_goal": ag, "desired_goal": torch.rand(4, 5, 2), "next": {"achieved_goal": ag}},
                         [4, 5]))
    lams = []
    for _ in range(7):
        rb.sample()
        lams.append(sampler.last_lambda)
    # lambda = 1.5^step with step 0, 1, 2, then restarting at 0
    assert lams == [1.0, 1.5, 2.25, 1.0, 1.5, 2.25, 1.0]
    with pytest.raises(ValueError, match="lambda_reset_every must be None or an integer >= 1, got 0"):
        CHERSampler(lambda_reset_every=0)


def test_builder_restarts_lambda_every_epoch_on_request():
    from torchrl_hcg.trainers import build_trainer, validate_config

    cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "cher", "size": 2000}, "model": {"hidden": [16]},
           "cher": {"lambda_reset": "epoch"},
           "trainer": {"epochs": 1, "cycles_per_epoch": 3, "updates_per_cycle": 5, "batch_size": 16,
                       "test_episodes": 1}}
    trainer = build_trainer(cfg)
    try:
        assert trainer.replay_buffer.sampler.lambda_reset_every == 15
    finally:
        trainer.collector.shutdown()
    cfg["cher"]["lambda_reset"] = "cycle"
    with pytest.raises(ValueError, match=r"cher\.lambda_reset='cycle' is unknown; expected one of \['never', 'epo"):
        validate_config(cfg)


def _unit_proximity_buffer(sampler, batch_size=8, seed=0):
    """Every candidate's proximity is 1: pre-step achieved goals 0, HER goals (1, 0),
    stored desired goals (0, 1); so the greedy's weights are -λ exactly."""
    from tensordict import TensorDict

    rb = make_episode_buffer(capacity=100, horizon=5, sampler=sampler, batch_size=batch_size,
                             generator=torch.Generator().manual_seed(seed))
    her = torch.zeros(4, 5, 2)
    her[..., 0] = 1.0
    desired = torch.zeros(4, 5, 2)
    desired[..., 1] = 1.0
    obs = torch.arange(20.0).reshape(4, 5, 1)  # codes the stored transition
    rb.extend(TensorDict({"observation": obs, "achieved_goal": torch.zeros(4, 5, 2), "desired_goal": desired,
                          "next": {"achieved_goal": her}}, [4, 5]))
    return rb


def test_a_block_of_steps_is_one_selection_and_one_lambda_per_step(monkeypatch):
    import torchrl_hcg.data.cher as cher

    weights = []
    real = cher.greedy_select

    def spy(sim, w, k, **kwargs):
        weights.append(w.clone())
        return real(sim, w, k, **kwargs)

    monkeypatch.setattr(cher, "greedy_select", spy)
    sampler = CHERSampler(num_candidates=8, num_selected=4, lambda_growth=0.5, lambda_reset_every=3,
                          step_batch_size=8)
    rb = _unit_proximity_buffer(sampler)
    batch = rb.sample(32)  # 4 steps of 8, as optim.sample_block draws a cycle
    assert batch.shape == (32,)
    # per step: groups_for(8) = 2 groups of 8 candidates -> 4; 4 steps: 8 groups, 64 candidates
    w = weights[-1]
    assert w.shape == (8, 8) and sampler.last_num_candidates == 64
    # step i's two groups carry step i's λ: 1.5^0, 1.5^1, 1.5^2, then the restart: 1.5^0
    assert torch.equal(w, -torch.tensor([1.0, 1.0, 1.5, 1.5, 2.25, 2.25, 1.0, 1.0]).unsqueeze(-1).expand(8, 8))
    assert sampler.learning_step == 1 and sampler.last_lambda == 1.0
    # the next call (one step) goes on from there, as after 4 single calls
    rb.sample(8)
    assert torch.equal(weights[-1], torch.full((2, 8), -1.5))
    assert sampler.learning_step == 2
    # a size that is not a multiple of step_batch_size is one step
    rb.sample(12)
    assert sampler.learning_step == 0  # step 2 was the last before the restart
    with pytest.raises(ValueError, match="step_batch_size must be None or an integer >= 1, got 0"):
        CHERSampler(step_batch_size=0)


def test_a_block_keeps_each_steps_rows_in_its_slice():
    # keeping every candidate (deterministic greedy), a block of m steps is HER's draw of m * B
    # rows in draw order: step i's rows are its own candidates, in slice i
    def draw(step_batch_size, sizes):
        sampler = CHERSampler(num_candidates=4, num_selected=4, stochastic=False, step_batch_size=step_batch_size)
        rb = _unit_proximity_buffer(sampler, seed=3)
        return torch.cat([rb.sample(n)["observation"][:, 0] for n in sizes]), sampler

    block, sampler = draw(8, [32])
    single, _ = draw(None, [32])
    assert sampler.learning_step == 4
    assert torch.equal(block, single)
    # and within a step nothing is reordered against the single-step call
    one, _ = draw(8, [8])
    assert torch.equal(one, draw(None, [8])[0])


def test_block_sampling_trainer_counts_each_update_as_a_step():
    from torchrl_hcg.trainers import build_trainer

    cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "cher", "size": 2000}, "model": {"hidden": [16]},
           "optim": {"sample_block": True},
           "trainer": {"epochs": 1, "cycles_per_epoch": 3, "updates_per_cycle": 5, "batch_size": 16,
                       "test_episodes": 1}}
    trainer = build_trainer(cfg)
    try:
        assert trainer.replay_buffer.sampler.step_batch_size == 16
        trainer.collect()
        trainer.update()  # one sample(5 * 16) call
        assert trainer.replay_buffer.sampler.learning_step == 5
    finally:
        trainer.collector.shutdown()
