"""Smoke run of recipes/ddpg_hcg.py on FetchReach-v4 with tiny sizes, then a resume."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "env.name=FetchReach-v4",
    "trainer.cycles_per_epoch=2",
    "trainer.updates_per_cycle=3",
    "trainer.batch_size=32",
    "trainer.test_episodes=1",
    "replay.size=5000",
    "model.hidden=[32,32]",
    "logger.progress=false",
]


def _run(args, cwd):
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "ddpg_hcg.py"), *args],
        cwd=cwd, capture_output=True, text=True, timeout=300,
        env={**__import__("os").environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"},
    )


def _rows(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_recipe_smoke_and_resume(tmp_path):
    run_dir = tmp_path / "run"
    out = _run([*TINY, "trainer.epochs=1", f"logger.run_dir={run_dir}"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("metrics.csv", "metrics.jsonl", "config.yaml", "success_rate.png", "checkpoint/trainer.pt"):
        assert (run_dir / name).exists(), name
    assert list((run_dir / "wandb").glob("offline-run-*")), "wandb offline run missing"
    rows = _rows(run_dir)
    assert [r["env_steps"] for r in rows] == [200]
    assert "eval/success_rate" in (run_dir / "metrics.csv").read_text().splitlines()[0]

    out = _run([f"resume={run_dir}", "trainer.epochs=2"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = _rows(run_dir)
    assert [r["env_steps"] for r in rows] == [200, 400]
    assert [r["grad_steps"] for r in rows] == [6, 12]


@pytest.mark.parametrize(
    "arg, pattern",
    [("replay.kind=nope", "replay.kind='nope' is unknown"), ("trainer.batch_size=0", "trainer.batch_size must be a positive")],
)
def test_recipe_rejects_bad_config(tmp_path, arg, pattern):
    out = _run([*TINY, arg, f"logger.run_dir={tmp_path / 'x'}"], cwd=tmp_path)
    assert out.returncode != 0
    assert pattern in out.stderr
