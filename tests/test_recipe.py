"""Smoke run of recipes/ddpg_hcg.py on FetchReach-v4 with tiny sizes, then a resume."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import SUBPROCESS_TIMEOUT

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


def _run(args, cwd, timeout=SUBPROCESS_TIMEOUT):
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "ddpg_hcg.py"), *args],
        cwd=cwd, capture_output=True, text=True, timeout=timeout,
        env={**__import__("os").environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"},
    )


def _rows(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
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

    # a fresh run into the folder would erase it: refused, nothing touched
    before = (run_dir / "metrics.jsonl").read_bytes()
    out = _run([*TINY, "trainer.epochs=1", f"logger.run_dir={run_dir}"], cwd=tmp_path)
    assert out.returncode != 0 and "already holds a run" in out.stderr
    assert (run_dir / "metrics.jsonl").read_bytes() == before

    out = _run([f"resume={run_dir}", "trainer.epochs=2"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = _rows(run_dir)
    assert [r["env_steps"] for r in rows] == [200, 400]
    assert [r["grad_steps"] for r in rows] == [6, 12]
    # the resumed run logs into its own folder, not into one named after the default env
    assert not (tmp_path / "runs").exists()
    assert "resumed from" in (run_dir / "ddpg_hcg.log").read_text()
    # a resume that would change the run is refused before anything is written
    out = _run([f"resume={run_dir}", "env.name=PointMassGoal-v0", "trainer.epochs=3"], cwd=tmp_path)
    assert out.returncode != 0 and "env.name: PointMassGoal-v0 (the run has FetchReach-v4)" in out.stderr
    assert [r["env_steps"] for r in _rows(run_dir)] == [200, 400]


@pytest.mark.parametrize(
    "arg, pattern",
    [("replay.kind=nope", "replay.kind='nope' is unknown"),
     ("trainer.batch_size=0", "trainer.batch_size=0 is not allowed; expected a number >= 1"),
     ("trainer.batch_size=big", "Value 'big' of type 'str' could not be converted to Integer"),  # hydra: the schema
     ("hcg.eps_2=0.5", "Key 'eps_2' not in 'HCGConfig'")],
)
@pytest.mark.slow  # a hydra subprocess per case; test_builder checks the same fields in-process
def test_recipe_rejects_bad_config(tmp_path, arg, pattern):
    out = _run([*TINY, arg, f"logger.run_dir={tmp_path / 'x'}"], cwd=tmp_path)
    assert out.returncode != 0
    assert pattern in out.stderr


@pytest.mark.slow
def test_multirun_with_resume_auto_is_a_resumable_grid(tmp_path):
    """The local path of the multi-machine grid: hydra multirun (basic launcher) with
    resume=auto; launching the same sweep again continues every run from its checkpoint."""
    sweep = [
        "-m", "env.name=PointMassGoal-v0", "replay.kind=her", "seed=0,1", "resume=auto",
        "logger.run_dir=" + str(tmp_path) + "/grid/${env.name}/${replay.kind}/seed${seed}",
        "trainer.cycles_per_epoch=2", "trainer.updates_per_cycle=2", "trainer.batch_size=16",
        "trainer.test_episodes=1", "replay.size=2000", "model.hidden=[16,16]", "logger.backends=[csv]",
        "logger.progress=false", "hydra.sweep.dir=" + str(tmp_path / "multirun"),
    ]
    out = _run([*sweep, "trainer.epochs=1"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    dirs = [tmp_path / "grid" / "PointMassGoal-v0" / "her" / f"seed{s}" for s in (0, 1)]
    assert [[r["env_steps"] for r in _rows(d)] for d in dirs] == [[100], [100]]
    assert (out.stdout + out.stderr).count("resume=auto: starting") == 2
    out = _run([*sweep, "trainer.epochs=2"], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (out.stdout + out.stderr).count("resume=auto: continuing") == 2
    assert [[r["env_steps"] for r in _rows(d)] for d in dirs] == [[100, 200], [100, 200]]
    assert "seed: 1" in (dirs[1] / "config.yaml").read_text()


def _cpu_key() -> str:
    """``vendor_id``-ISA of this CPU (``GenuineIntel-avx512``, ``AuthenticAMD-avx2``, ...): the
    family whose fp32 kernels (and so whose floats) a reference run shares."""
    from torchrl_hcg.utils.provenance import cpu_info

    cpu = cpu_info()
    return f"{cpu['vendor']}-{cpu['level']}"


#: where the reference curves of each CPU family lie (tests/data/reproduce/README.md)
REFERENCES = {
    "GenuineIntel-avx512": ROOT / "docs" / "runs" / "ablation_reach",
    "AuthenticAMD-avx2": ROOT / "tests" / "data" / "reproduce" / "AuthenticAMD-avx2",
    "AuthenticAMD-avx512": ROOT / "tests" / "data" / "reproduce" / "AuthenticAMD-avx512",
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["her", "hcg"])
def test_recipe_reproduces_a_committed_run(tmp_path, kind):
    """The recipe's curves do not drift as the code changes: the first 3 epochs of a
    committed FetchReach run (seed 0, made by an earlier commit on a CPU of this family)
    come out again, every logged number but timings equal (the command is the one in the
    committed run's DONE.json). Floats are reproducible within a CPU family only
    (tests/data/reproduce/README.md), so the reference is this family's."""
    key = _cpu_key()
    if key not in REFERENCES:
        pytest.skip(f"no reference run for CPU family {key} (tests/data/reproduce/README.md says how to add one)")
    committed = ROOT / "docs" / "runs" / "ablation_reach" / "FetchReach-v4" / kind / "seed0"
    reference = REFERENCES[key] / "FetchReach-v4" / kind / "seed0" / "metrics.jsonl"
    done = json.loads((committed / "DONE.json").read_text())
    args = [a for a in done["command"][2:] if not a.startswith(("logger.run_dir=", "trainer.epochs="))]
    # the defaults when it was made: eps2 (now tied to Eq. 5), the SIR densities (now float64)
    # and the neighbours' Q'(s^i, a^i) computed for every next state (now for unfamiliar ones:
    # the targets are the same, but F is computed in another batch, and its float noise shows)
    args += ["hcg.eps2=1.0", "hcg.density_impl=cholesky32", "hcg.bound_values=all"] if kind == "hcg" else []
    run_dir = tmp_path / "run"
    # about 90-135 s alone on 2 cores; the limit only catches a hang
    out = _run([*args, "trainer.epochs=3", f"logger.run_dir={run_dir}"], cwd=tmp_path, timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    old = [json.loads(x) for x in reference.read_text().splitlines()][:3]
    new = _rows(run_dir)
    assert len(old) == len(new) == 3
    for a, b in zip(old, new):
        keys = [k for k in a if not k.startswith("time/") and k not in ("wall_time", "hcg/index_build_s")]
        assert {k: b.get(k) for k in keys} == {k: a[k] for k in keys}, (key, a["epoch"])
