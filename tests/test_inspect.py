"""torchrl_hcg.trainers.inspect and recipes/inspect_hcg.py on a small trained HCG run."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_hcg.trainers import build_trainer
from torchrl_hcg.trainers.inspect import (
    batch_composition,
    bound_by_motion,
    curriculum_sources,
    hcg_hook,
    sir_effect,
    sir_shift,
)
from torchrl_hcg.trainers.run import load_run

CFG = {
    "seed": 1, "env": {"name": "PointMassGoal-v0"}, "model": {"hidden": [32]},
    "hcg": {"num_clusters": 8, "curriculum_every": 1},
    "trainer": {"epochs": 2, "cycles_per_epoch": 3, "updates_per_cycle": 4, "batch_size": 64, "test_episodes": 1},
}


def _train(run_dir, kind):
    cfg = OmegaConf.create({**CFG, "replay": {"size": 5000, "kind": kind}})
    OmegaConf.save(cfg, run_dir / "config.yaml")
    trainer = build_trainer(cfg, run_dir=run_dir)
    trainer.train()
    trainer.collector.shutdown()
    return run_dir


@pytest.fixture(scope="module")
def hcg_run(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("hcg_run"), "hcg")


def test_bound_terms_are_what_the_loss_uses(hcg_run):
    trainer = load_run(hcg_run)
    try:
        trainer.loss.eps2 = 1e9  # every state with differing neighbours is unfamiliar: both cases occur
        td = trainer.replay_buffer.sample()
        terms = trainer.loss.bound_terms(td)
        value, info = trainer.loss.next_state_value(td)
        assert torch.equal(terms["value"], value)
        assert float(terms["replaced"].float().mean()) == pytest.approx(float(info["hcg/replaced_fraction"]))
        # a replaced value is Eq. 6's bound, any other is the usual target
        rep = terms["replaced"]
        assert bool(rep.any()) and bool((~rep).any()), rep.float().mean()
        assert bool((rep == (terms["has_neighbours"] & torch.isfinite(terms["F"]))).all())
        assert torch.equal(value[~rep], terms["q_policy"][~rep])
        assert torch.equal(value[rep], terms["bound"][rep])
    finally:
        trainer.collector.shutdown()


def test_bound_by_motion_splits_the_replaced_fraction(hcg_run):
    trainer = load_run(hcg_run)
    try:
        stats = bound_by_motion(trainer, batches=5)
    finally:
        trainer.collector.shutdown()
    assert stats["transitions"] == 5 * 64
    for key in ("moving", "replaced"):
        assert 0.0 <= stats[key] <= 1.0
    # the overall fraction is the mixture of the moving and static ones
    parts = [(stats["moving"], stats["replaced_moving"]), (1 - stats["moving"], stats["replaced_static"])]
    assert stats["replaced"] == pytest.approx(sum(w * f for w, f in parts if not math.isnan(f)))


def test_counterfactual_bound_on_a_bound_off_run(hcg_run):
    """counterfactual=True gives, on a run with the bound off, the terms of the bound on:
    the same replaced fraction as the bound-on loss on the same draws, use_bound restored."""
    trainer = load_run(hcg_run)
    try:
        trainer.loss.eps2 = 1e9  # every state with differing neighbours is unfamiliar

        def draws(**kw):  # the same replay draws for each call
            torch.manual_seed(5)
            for rng in {id(g): g for g in (trainer.replay_buffer._rng, trainer.replay_buffer.sampler._rng)
                        if g is not None}.values():
                rng.manual_seed(5)
            return bound_by_motion(trainer, batches=3, **kw)

        on = draws()
        trainer.loss.use_bound = False
        off = draws()
        would = draws(counterfactual=True)
        assert trainer.loss.use_bound is False  # restored
    finally:
        trainer.collector.shutdown()
    assert on["replaced"] > 0 and off["replaced"] == 0.0 and math.isnan(off["replaced_change"])
    assert would["counterfactual"] == 1.0 and on["counterfactual"] == 0.0
    for key in ("replaced", "replaced_change", "replaced_lowered", "replaced_abs_change"):
        assert would[key] == on[key], key
    assert 0.0 <= on["replaced_lowered"] <= 1.0 and on["replaced_abs_change"] >= abs(on["replaced_change"])


def test_curriculum_sources_leaves_the_sampler_as_it_was(hcg_run):
    trainer = load_run(hcg_run)
    try:
        sampler = hcg_hook(trainer).sampler
        trainer.replay_buffer.sample()
        before = sampler.hindsight_counts
        assert before.sum() > 0
        out = curriculum_sources(trainer, points=512, batches=4, generator=torch.Generator().manual_seed(0))
        assert torch.equal(sampler.hindsight_counts, before)
    finally:
        trainer.collector.shutdown()
    assert out["index"]["clusters"] == 8
    full, hind = out["all_points"], out["hindsight_points"]
    assert hind["points"] <= full["points"] <= 512
    for c in (full, hind):
        assert c["max_entropy"] == pytest.approx(math.log(8))
        for key in ("p_ve", "p_he", "p_skewed"):
            assert 0.0 <= c[f"entropy_{key}"] <= c["max_entropy"] + 1e-6
            assert 0.0 <= c[f"{key}_on_original"] <= 1.0 + 1e-6
    assert full["p_he_on_original"] == pytest.approx(hind["p_he_on_original"])  # the same draws


def test_inspect_refuses_a_her_run(tmp_path):
    _train(tmp_path, "her")
    trainer = load_run(tmp_path)
    try:
        with pytest.raises(ValueError, match="replay.kind=hcg"):
            bound_by_motion(trainer)
    finally:
        trainer.collector.shutdown()


@pytest.mark.slow
def test_inspect_recipe_json(hcg_run):
    script = Path(__file__).resolve().parents[1] / "recipes" / "inspect_hcg.py"
    out = subprocess.run([sys.executable, str(script), str(hcg_run), "--batches", "2", "--json"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    (report,) = [json.loads(line) for line in out.stdout.splitlines()]  # stdout holds the JSON alone
    assert report["bound"]["transitions"] == 2 * 64
    assert set(report["curriculum"]) >= {"all_points", "hindsight_points", "index"}
    missing = subprocess.run([sys.executable, str(script), str(hcg_run / "nope")], capture_output=True, text=True)
    assert missing.returncode != 0 and "no config.yaml" in missing.stderr


@pytest.fixture(scope="module")
def cher_run(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("cher_run"), "cher")


def test_batch_composition_of_cher_under_a_large_lambda(cher_run):
    trainer = load_run(cher_run, rebuild_index=False)
    try:
        sampler = trainer.replay_buffer.sampler
        assert sampler.learning_step == 2 * 3 * 4  # restored: one step per gradient step
        out = {}
        for step in (0, 200_000):  # λ = 1, then e^20: proximity dominates diversity
            sampler.learning_step = step
            torch.manual_seed(0)
            out[step] = batch_composition(trainer, batches=4)
            assert sampler.learning_step == step + 4  # the draws advance the sampler as training does
        reference = batch_composition(trainer, batches=8, reference=True, generator=torch.Generator().manual_seed(0))
        again = batch_composition(trainer, batches=8, reference=True, generator=torch.Generator().manual_seed(0))
        assert sampler.learning_step == 200_004  # the reference draws leave the run's sampler alone
    finally:
        trainer.collector.shutdown()
    assert reference == again  # seeded
    # plain HER on the same buffer relabels 1 - 1/(1 + 4) = 0.8 of its draws
    assert reference["transitions"] == 8 * 64 and abs(reference["relabelled"] - 0.8) < 0.1
    early, late = out[0], out[200_000]
    for stats in (early, late):
        assert stats["transitions"] == 4 * 64
        for key in ("relabelled", "reward_zero", "met_before", "moving"):
            assert 0.0 <= stats[key] <= 1.0
    # the 128 -> 64 selection keeps goals close to what was achieved once λ is large:
    # fewer original goals, more goals met already, a smaller goal distance
    assert late["goal_distance"] < early["goal_distance"]
    assert late["met_before"] > early["met_before"] and late["relabelled"] >= early["relabelled"]


@pytest.mark.slow
def test_inspect_replay_recipe(cher_run, hcg_run):
    script = Path(__file__).resolve().parents[1] / "recipes" / "inspect_replay.py"
    out = subprocess.run([sys.executable, str(script), str(cher_run), str(hcg_run), "--batches", "2",
                          "--learning-steps", "0", "50000", "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [json.loads(line) for line in out.stdout.splitlines()]  # every stdout line is JSON
    # the CHER run at two learning steps, then its HER reference; the HCG run and its reference
    assert [(r["sampler"], r.get("learning_step")) for r in rows] == [
        ("run", 0), ("run", 50_000), ("her_reference", None), ("run", None), ("her_reference", None)]
    assert rows[1]["lambda"] == pytest.approx(1.0001**50_000) and rows[3]["lambda"] is None
    assert all(r["transitions"] == 2 * 64 for r in rows)
    # --set rebuilds the run with another sampler config before restoring its checkpoint
    code = subprocess.run([sys.executable, str(script), str(cher_run), "--batches", "1", "--json", "--set",
                           "cher.num_neighbours=1", "cher.symmetric=false", "cher.subset_size=3"],
                          capture_output=True, text=True)
    assert code.returncode == 0, code.stderr[-2000:]
    first = json.loads(code.stdout.splitlines()[0])
    assert "num_neighbours=1" in first["repr"] and "subset_size=3" in first["repr"]
    assert "symmetric=False" in first["repr"] and first["learning_step"] == 2 * 3 * 4


def test_composition_counts_by_hand():
    from torchrl_hcg.trainers.inspect import _composition

    def reward(achieved, goal):  # Fetch's sparse reward, threshold 0.05
        return -((achieved - goal).norm(dim=-1) > 0.05).float()

    ag = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    ag_next = torch.tensor([[0.0, 0.0], [0.3, 0.4], [1.0, 1.0]])  # only the second moves (by 0.5)
    goal = torch.tensor([[0.01, 0.0], [0.3, 0.4], [2.0, 1.0]])
    mask = torch.tensor([True, True, False])
    out = _composition(ag, ag_next, goal, mask, reward, tol=1e-3)
    # met after the step: 1st (0.01) and 2nd (0); met before: 1st only; |g - ag| = 0.01 + 0.5 + 1
    assert out == pytest.approx({"relabelled": 2, "reward_zero": 2, "met_before": 1, "moving": 1,
                                 "goal_distance": 1.51})


def test_sir_shift_by_hand():
    """Row 0: four copies of one goal (the object stays put): nothing can move, whatever the
    weights. Row 1: goals a, a, b, c with weights 2:1:1:1 against the flat draw: a gets
    3/5 against 1/2, b and c 1/5 against 1/4, so the total variation is (0.1 + 0.05 + 0.05) / 2."""
    cand = torch.tensor([[[5.0], [5.0], [5.0], [5.0]], [[0.0], [0.0], [1.0], [2.0]]])
    logw = torch.tensor([[math.log(4), 0.0, 0.0, 0.0], [math.log(2), 0.0, 0.0, 0.0]])
    out = sir_shift(cand, logw, torch.zeros(4))
    assert out["static"].tolist() == [True, False]
    assert out["shift"][0] == 0.0
    assert float(out["shift"][1]) == pytest.approx(0.1)
    assert float(out["ess"][1]) == pytest.approx(1 / (4 / 25 + 3 / 25))  # 25/7
    assert float(out["max_weight"][1]) == pytest.approx(0.4)
    # against a prior that already is the draw, nothing moves
    assert float(sir_shift(cand, logw, logw[1])["shift"][1]) == pytest.approx(0.0, abs=1e-12)


def test_sir_effect_on_a_trained_run(hcg_run):
    trainer = load_run(hcg_run)
    try:
        sampler = hcg_hook(trainer).sampler
        rng = sampler._generator()
        before = rng.get_state() if rng is not None else torch.get_rng_state()
        out = sir_effect(trainer, 2000, generator=torch.Generator().manual_seed(0))
        after = rng.get_state() if rng is not None else torch.get_rng_state()
        assert torch.equal(before, after)  # the run's draws are not disturbed
        assert out["candidate_pool"] == "future" and out["candidates"] == sampler.num_candidates
        assert 0.0 <= out["static_rows"] <= 1.0 and 0.0 <= out["shift"] <= out["shift_moving"] + 1e-12 <= 1.0
        assert out["batch_shift"] == pytest.approx(sampler.relabel_prob * out["shift"])
        assert 1.0 <= out["ess"] <= sampler.num_candidates + 1e-9
        # the same transitions under the pool: 1 + F + S candidates, every row drawn; the sampler keeps its pool
        pool = sir_effect(trainer, 2000, candidate_pool="pool", generator=torch.Generator().manual_seed(0))
        assert pool["candidates"] == 1 + sampler.num_candidates + sampler.pool_candidates
        assert pool["batch_shift"] == pytest.approx(pool["shift"])
        assert sampler.candidate_pool == "future"
        # a flat curriculum moves nothing: the draw is HER's
        sampler.log_weights = lambda features: torch.zeros(features.shape[0])
        flat = sir_effect(trainer, 2000, generator=torch.Generator().manual_seed(0))
        assert flat["shift"] == pytest.approx(0.0, abs=1e-12)
        assert flat["ess"] == pytest.approx(sampler.num_candidates)
        with pytest.raises(ValueError, match="candidate_pool"):
            sir_effect(trainer, 10, candidate_pool="nope")
        with pytest.raises(ValueError, match="--sir-transitions.*got 0"):
            sir_effect(trainer, 0)
    finally:
        trainer.collector.shutdown()
