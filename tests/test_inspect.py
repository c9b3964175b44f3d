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
from torchrl_hcg.trainers.inspect import bound_by_motion, curriculum_sources, hcg_hook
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


@pytest.fixture(scope="module")
def hcg_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("hcg_run")
    _train(d, "hcg")
    return d


def test_bound_terms_are_what_the_loss_uses(hcg_run):
    trainer = load_run(hcg_run)
    try:
        td = trainer.replay_buffer.sample()
        terms = trainer.loss.bound_terms(td)
        value, info = trainer.loss.next_state_value(td)
        assert torch.equal(terms["value"], value)
        assert float(terms["replaced"].float().mean()) == pytest.approx(float(info["hcg/replaced_fraction"]))
        # a replaced value is Eq. 6's bound, any other is the usual target
        rep = terms["replaced"]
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


def test_inspect_recipe_json(hcg_run):
    script = Path(__file__).resolve().parents[1] / "recipes" / "inspect_hcg.py"
    out = subprocess.run([sys.executable, str(script), str(hcg_run), "--batches", "2", "--json"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["bound"]["transitions"] == 2 * 64
    assert set(report["curriculum"]) >= {"all_points", "hindsight_points", "index"}
    missing = subprocess.run([sys.executable, str(script), str(hcg_run / "nope")], capture_output=True, text=True)
    assert missing.returncode != 0 and "no config.yaml" in missing.stderr
