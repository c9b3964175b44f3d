"""The grid runner on the small env: 2 methods × 2 seeds at tiny sizes, then a resume."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import SUBPROCESS_TIMEOUT, autogroup_writable

from torchrl_hcg.utils.grid import plan_grid
from torchrl_hcg.utils.plotting import load_runs

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "trainer.cycles_per_epoch=2", "trainer.updates_per_cycle=2", "trainer.batch_size=16",
    "trainer.test_episodes=1", "replay.size=2000", "model.hidden=[16,16]", "logger.backends=[csv]",
    "hcg.rebuild_every=2", "hcg.curriculum_every=1", "hcg.num_clusters=4",
]


def _grid(root, epochs):
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(root), "--tasks", "PointMassGoal-v0",
         "--methods", "her", "hcg", "--seeds", "0", "1", "--jobs", "2", "--", f"trainer.epochs={epochs}", *TINY],
        capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT, env={**os.environ, "WANDB_MODE": "offline"},
    )


def _steps(run_dir):
    return [json.loads(x)["env_steps"] for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_grid_runs_skips_finished_and_resumes(tmp_path):
    out = _grid(tmp_path, 1)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = plan_grid(tmp_path, ["PointMassGoal-v0"], ["her", "hcg"], [0, 1])
    for r in runs:
        assert r.done and (r.run_dir / "metrics.csv").exists() and (r.run_dir / "config.yaml").exists()
        assert _steps(r.run_dir) == [100]  # 2 cycles × 2 episodes × T=25
    assert (tmp_path / "figure2_success.png").exists()

    # export the finished runs' small files: a grid pointed at the export skips them all
    dest = tmp_path.parent / (tmp_path.name + "_export")
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path),
                          "--tasks", "PointMassGoal-v0", "--methods", "her", "hcg", "--seeds", "0", "1",
                          "--export", str(dest)], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert out.returncode == 0 and "exported 4 of 4 runs" in out.stderr, out.stderr[-3000:]
    exported = plan_grid(dest, ["PointMassGoal-v0"], ["her", "hcg"], [0, 1])
    assert all(r.done and not (r.run_dir / "checkpoint").exists() for r in exported)
    assert load_runs(dest) == load_runs(tmp_path)
    # the export says how to rerun the grid and which commit / CPU made each run, without machine paths
    done = json.loads((exported[0].run_dir / "DONE.json").read_text())
    assert done["grid_command"][:3] == ["python", "recipes/run_grid.py", "--root"]
    assert done["grid_command"][3].endswith(tmp_path.name)
    (seg,) = [json.loads(x) for x in (exported[0].run_dir / "provenance.jsonl").read_text().splitlines()]
    assert seg["event"] == "start" and seg["machine"]["cpu"]["model"]
    assert not any(str(tmp_path) in p.read_text() for r in exported for p in r.run_dir.iterdir())

    # interrupt one run: it has a checkpoint at epoch 1 but no DONE marker; ask for 2 epochs
    victim = runs[3]
    (victim.run_dir / "DONE.json").unlink()
    stamps = {r.run_dir: (r.run_dir / "metrics.jsonl").stat().st_mtime_ns for r in runs}
    out = _grid(tmp_path, 2)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "skip PointMassGoal-v0/her/seed0" in out.stderr and "resume PointMassGoal-v0/hcg/seed1" in out.stderr
    assert _steps(victim.run_dir) == [100, 200]  # continued from its checkpoint, nothing redone
    for r in runs[:3]:
        assert (r.run_dir / "metrics.jsonl").stat().st_mtime_ns == stamps[r.run_dir]  # untouched


@pytest.mark.slow
def test_grid_ablation_variants_figures_and_wandb(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path), "--tasks", "PointMassGoal-v0",
         "--methods", "her", "hcg", "--seeds", "0", "--jobs", "2", "--vary", "hcg.lipschitz=0.5",
         "--", "trainer.epochs=1", *TINY],
        capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT, env={**os.environ, "WANDB_MODE": "offline"},
    )
    assert out.returncode == 0, out.stderr[-3000:]
    variant = tmp_path / "PointMassGoal-v0" / "hcg,hcg.lipschitz=0.5" / "seed0"
    assert (variant / "DONE.json").exists()
    cfg = (variant / "config.yaml").read_text()
    assert "lipschitz: 0.5" in cfg and "kind: hcg" in cfg
    assert "lipschitz: 5.0" in (tmp_path / "PointMassGoal-v0" / "hcg" / "seed0" / "config.yaml").read_text()
    assert "[3/3] done" in out.stderr
    for png in ("figure2_success.png", "figure3_ablation.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"
    media = list((tmp_path / "figures" / "wandb").glob("offline-run-*/files/media/images/*.png"))
    assert sorted(p.name.split("_0_")[0] for p in media) == ["figure2_success", "figure3_ablation"]


def test_vary_spec_errors():
    import pytest

    from torchrl_hcg.utils.grid import parse_vary

    with pytest.raises(ValueError, match="KEY=V1,V2"):
        parse_vary(["hcg.lipschitz"])
    with pytest.raises(ValueError, match="got 'hcg.lipschitz='"):
        parse_vary(["hcg.lipschitz="])


def test_grid_status_states(tmp_path):
    from torchrl_hcg.utils.grid import grid_status

    runs = plan_grid(tmp_path, ["T"], ["her", "hcg"], [0, 1])
    done, partial, started, _ = runs
    for r in (done, partial, started):
        r.run_dir.mkdir(parents=True)
    (done.run_dir / "DONE.json").write_text("{}")
    (partial.run_dir / "checkpoint").mkdir()
    (partial.run_dir / "checkpoint" / "trainer.pt").write_bytes(b"")
    (partial.run_dir / "config.yaml").write_text("seed: 0\n")
    (partial.run_dir / "metrics.jsonl").write_text(
        json.dumps({"env_steps": 20000.0, "eval/success_rate": 0.25, "wall_time": 90.0}) + "\n"
        + '{"env_steps": 3')  # a line being written: ignored
    lines = grid_status(runs)
    assert lines[0].split() == ["run", "state", "env", "steps", "success", "wall", "min", "left", "min"]
    assert [line.split() for line in lines[1:-1]] == [
        ["T/her/seed0", "done", "-", "-", "-", "0"],
        ["T/hcg/seed0", "partial", "20,000", "0.25", "1.5", "?"],
        ["T/her/seed1", "started", "-", "-", "-", "?"],
        ["T/hcg/seed1", "todo", "-", "-", "-", "?"],
    ]
    assert lines[-1] == "left: ? (no finished run of hcg, her to go by)"


def _metrics(run, *rows):
    run.run_dir.mkdir(parents=True, exist_ok=True)
    (run.run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_grid_status_estimates_minutes_left(tmp_path):
    from torchrl_hcg.utils.grid import grid_status

    runs = plan_grid(tmp_path, ["A", "B"], ["her"], [0, 1], order="methods")
    a0, a1, b0, b1 = runs
    assert [(r.task, r.seed) for r in runs] == [("A", 0), ("A", 1), ("B", 0), ("B", 1)]
    # A/her/seed0 finished: 300k steps in 60 min
    _metrics(a0, {"env_steps": 300_000.0, "eval/success_rate": 0.5, "wall_time": 3600.0})
    (a0.run_dir / "DONE.json").write_text("{}")
    # A/her/seed1 at 100k: 60 min x (1 - 100k / 300k) = 40 min left
    _metrics(a1, {"env_steps": 100_000.0, "eval/success_rate": 0.0, "wall_time": 900.0})
    lines = grid_status(runs, jobs=2)
    left = [line.split()[-1] for line in lines[1:-1]]
    # task B has no finished run: estimated from task A's (marked *)
    assert left == ["0", "40", "60*", "60*"]
    assert lines[-1] == ("left: about 2.7 run-hours, 1.3 h at 2 at a time "
                         "(* estimated from other tasks or the base method)")
    variant = plan_grid(tmp_path, ["A"], ["her"], [0], vary={"trainer.x": ["1"]})
    assert [r.method for r in variant] == ["her", "her,trainer.x=1"]
    assert grid_status(variant)[2].split()[-1] == "60*"  # the variant goes by its base method


def test_export_leaves_no_machine_path(tmp_path, monkeypatch):
    import json

    from torchrl_hcg.utils.grid import export_runs, plan_grid

    monkeypatch.chdir(tmp_path)
    (run,) = plan_grid(tmp_path / "runs" / "g", ["T"], ["her"], [0])
    run.run_dir.mkdir(parents=True)
    cmd = [str(tmp_path / ".venv/bin/python"), "/elsewhere/frozen/recipes/ddpg_hcg.py", f"logger.run_dir={run.run_dir}"]
    (run.run_dir / "DONE.json").write_text(json.dumps({"command": cmd, "seconds": 1.0}))
    (run.run_dir / "config.yaml").write_text(f"resume: {run.run_dir}\nlogger:\n  run_dir: {run.run_dir}\n")
    (run.run_dir / "metrics.jsonl").write_text("{}\n")
    (out,) = export_runs([run], tmp_path / "docs" / "runs")
    done = json.loads((out / "DONE.json").read_text())
    assert done["command"] == [".venv/bin/python", "recipes/ddpg_hcg.py", "logger.run_dir=runs/g/T/her/seed0"]
    assert (out / "config.yaml").read_text() == "resume: runs/g/T/her/seed0\nlogger:\n  run_dir: runs/g/T/her/seed0\n"
    assert str(tmp_path) not in (out / "config.yaml").read_text() + (out / "DONE.json").read_text()


def test_export_of_unfinished_runs_with_progress_and_note(tmp_path, monkeypatch):
    import json

    from torchrl_hcg.utils.grid import export_runs, plan_grid

    monkeypatch.chdir(tmp_path)
    runs = plan_grid(tmp_path / "runs", ["T"], ["her"], [0, 1, 2])
    started, logged, _ = runs  # seed 0: no epoch logged yet; seed 1: two epochs; seed 2: never started
    for run in (started, logged):
        run.run_dir.mkdir(parents=True)
        (run.run_dir / "config.yaml").write_text(f"logger:\n  run_dir: {run.run_dir}\n")
    rows = [{"epoch": 1, "env_steps": 100000.0, "eval/success_rate": 0.07},
            {"epoch": 2, "env_steps": 200000.0, "eval/success_rate": 0.09}]
    (logged.run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"epoch": 3, "en')
    (started.run_dir / "metrics.jsonl").write_text("")
    seg = {"event": "start", "argv": ["ddpg_hcg.py", f"logger.run_dir={logged.run_dir}"], "env_steps": 0}
    (logged.run_dir / "provenance.jsonl").write_text(json.dumps(seg) + "\n")
    dest = tmp_path / "docs" / "runs"
    assert export_runs(runs, dest) == []  # by default only finished runs
    (out,) = export_runs(runs, dest, unfinished=True, note="tag paper-23")
    assert out == dest / "T" / "her" / "seed1"
    progress = json.loads((out / "PROGRESS.json").read_text())
    assert progress == {"finished": False, "epochs": 2, "env_steps": 200000, "success_rate": 0.09,
                        "note": "tag paper-23"}
    assert not (out / "DONE.json").exists()
    assert json.loads((out / "provenance.jsonl").read_text())["argv"][1] == "logger.run_dir=runs/T/her/seed1"
    assert str(tmp_path) not in "".join(p.read_text() for p in out.iterdir())
    # the run finishes: a later export replaces the partial one, PROGRESS.json goes, the note joins DONE.json
    (logged.run_dir / "DONE.json").write_text(json.dumps({"command": ["x"], "seconds": 2.0}))
    (logged.run_dir / "provenance.jsonl").unlink()  # (an older run folder, written before provenance existed)
    (out,) = export_runs(runs, dest, unfinished=True, note="tag paper-23")
    assert sorted(p.name for p in out.iterdir()) == ["DONE.json", "config.yaml", "metrics.jsonl"]
    assert json.loads((out / "DONE.json").read_text()) == {"command": ["x"], "seconds": 2.0, "note": "tag paper-23"}


def test_jobs_default_to_what_fits_and_oversubscription_is_warned(tmp_path):
    from torchrl_hcg.utils.grid import auto_jobs, busy_cores

    # scale=paper: a 2-thread learner; on 2 cores one run at a time, on 16 eight
    assert busy_cores(2, 2) == 2 and auto_jobs(2, 2) == 1 and auto_jobs(16, 2) == 8
    assert busy_cores(1, 2, "overlap") == 3  # the workers step beside the learner
    script = [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path), "--tasks",
              "PointMassGoal-v0", "--methods", "her", "--seeds", "0", "--status"]
    cores = len(os.sched_getaffinity(0))
    out = subprocess.run([*script, "--", "threads=2"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"--jobs {max(1, cores // 2)}: {cores} usable cores, each run keeps 2 busy" in out.stderr
    out = subprocess.run([*script, "--jobs", str(cores), "--", "threads=2"], capture_output=True, text=True,
                         timeout=SUBPROCESS_TIMEOUT)
    assert out.returncode == 0 and "will slow each other" in out.stderr, out.stderr[-2000:]
    bad = subprocess.run([*script, "--jobs", "0"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert bad.returncode != 0 and "--jobs must be >= 1, got 0" in bad.stderr


def test_estimate_goes_by_median_epochs_and_finished_runs_of_the_root(tmp_path):
    from torchrl_hcg.utils.grid import estimate_minutes_left, finished_runs, grid_status

    ref, run = plan_grid(tmp_path, ["T"], ["her"], [0, 1])
    # a finished run of 4 epochs of 100 steps: 6, 30 (beside another run), 6 and 8 min -> median 7 min an epoch
    _metrics(ref, *[{"env_steps": 100.0 * (i + 1), "time/epoch_s": 60.0 * m, "wall_time": 60.0 * sum(ms[:i + 1])}
                    for ms in ([6, 30, 6, 8],) for i, m in enumerate(ms)])
    (ref.run_dir / "DONE.json").write_text("{}")
    _metrics(run, {"env_steps": 100.0, "time/epoch_s": 420.0, "wall_time": 420.0})
    # by the median epoch: 7 min x 4 epochs = 28 min a run, 3 of 4 epochs to go = 21 min (the wall clock: 37.5)
    assert estimate_minutes_left([ref, run]) == [(0.0, False), (pytest.approx(21.0), False)]
    # the seed-1 grid alone sees the seed-0 run only through the root's finished runs
    assert finished_runs(tmp_path) == [ref]
    assert estimate_minutes_left([run]) == [(None, False)]
    assert estimate_minutes_left([run], finished_runs(tmp_path)) == [(pytest.approx(21.0), False)]
    assert grid_status([run], references=finished_runs(tmp_path))[1].split()[-1] == "21"
    # a run without epoch times goes by its final wall clock (60 min for 300 steps)
    (other,) = plan_grid(tmp_path, ["U"], ["her"], [0])
    _metrics(other, {"env_steps": 300.0, "wall_time": 3600.0})
    (other.run_dir / "DONE.json").write_text("{}")
    (todo,) = plan_grid(tmp_path, ["U"], ["her"], [1])
    assert estimate_minutes_left([todo], finished_runs(tmp_path)) == [(60.0, False)]


def test_a_deadline_defers_the_runs_that_would_not_finish(tmp_path):
    import time

    from torchrl_hcg.utils.grid import run_grid

    recipe = tmp_path / "fake_recipe.py"  # records that it ran and exits 0
    recipe.write_text("import pathlib, sys\n"
                      "d = [a.split('=', 1)[1] for a in sys.argv if a.startswith('logger.run_dir=')][0].strip(\"'\")\n"
                      "pathlib.Path(d, 'ran').write_text('1')\n")
    runs = plan_grid(tmp_path / "g", ["T"], ["her", "hcg", "ebp"], [0])
    need = {"her": 30.0, "hcg": 130.0, "ebp": None}  # minutes; ebp: nothing to go by
    events = []
    result = run_grid(runs, recipe, deadline=time.time() + 60 * 60, estimate=lambda r: need[r.method],
                      on_event=lambda what, r: events.append((what.split(" (")[0], r.method)))
    assert [r.method for r in result["ok"]] == ["her", "ebp"]
    assert [r.method for r in result["deferred"]] == ["hcg"]
    hcg = runs[1]
    assert not hcg.run_dir.exists()  # a deferred run is not touched
    assert all((r.run_dir / "ran").exists() and r.done for r in (runs[0], runs[2]))
    assert ("deferred", "hcg") in events
    with pytest.raises(ValueError, match="needs estimate="):
        run_grid(runs, recipe, deadline=time.time())


def test_finish_within_on_the_command_line(tmp_path):
    (ref, todo) = plan_grid(tmp_path, ["PointMassGoal-v0"], ["her"], [0, 1])
    _metrics(ref, {"env_steps": 1000.0, "time/epoch_s": 6000.0, "wall_time": 6000.0})  # 100 min a run
    (ref.run_dir / "DONE.json").write_text("{}")
    script = [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path), "--tasks",
              "PointMassGoal-v0", "--methods", "her", "--seeds", "1", "--no-plot"]
    out = subprocess.run([*script, "--finish-within", "30"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "deferred (about 100 min to go, 30 min before the deadline)" in out.stderr
    assert "0 done, 0 skipped (already finished), 0 failed, 1 deferred" in out.stderr
    assert not todo.run_dir.exists()
    status = subprocess.run([*script, "--status"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert status.stdout.splitlines()[1].split()[-1] == "100"  # --status goes by the root's finished runs too
    bad = subprocess.run([*script, "--finish-within", "0"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert bad.returncode != 0 and "--finish-within must be > 0 minutes, got 0" in bad.stderr


def test_estimates_from_exported_runs_on_a_new_root(tmp_path):
    """A new machine's grid root has no finished run; --estimate-from goes by exported ones."""
    export = tmp_path / "export"
    (ref,) = plan_grid(export, ["PointMassGoal-v0"], ["her"], [0])
    _metrics(ref, {"env_steps": 1000.0, "time/epoch_s": 3000.0, "wall_time": 3000.0})  # 50 min a run
    (ref.run_dir / "DONE.json").write_text("{}")
    script = [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path / "new"), "--tasks",
              "PointMassGoal-v0", "--methods", "her", "--seeds", "1", "--no-plot"]
    status = subprocess.run([*script, "--status"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert status.stdout.splitlines()[1].split()[-1] == "?"  # nothing to go by
    status = subprocess.run([*script, "--status", "--estimate-from", str(export)], capture_output=True, text=True,
                            timeout=SUBPROCESS_TIMEOUT)
    assert status.returncode == 0, status.stderr[-2000:]
    assert status.stdout.splitlines()[1].split()[-1] == "50"
    out = subprocess.run([*script, "--finish-within", "20", "--estimate-from", str(export)], capture_output=True,
                         text=True, timeout=SUBPROCESS_TIMEOUT)
    assert "deferred (about 50 min to go, 20 min before the deadline)" in out.stderr
    bad = subprocess.run([*script, "--status", "--estimate-from", str(tmp_path / "nope")], capture_output=True,
                         text=True, timeout=SUBPROCESS_TIMEOUT)
    assert bad.returncode == 2 and "--estimate-from" in bad.stderr and "not a folder" in bad.stderr


def test_variants_only_plans_and_runs_the_variants_alone(tmp_path):
    """``--variants-only``: an arm added after its method's default runs finished elsewhere
    (e.g. exported) runs alone, not with the default run again; a --vary that applies to
    no method is refused with the flag named."""
    import pytest

    runs = plan_grid(tmp_path, ["T"], ["her", "hcg"], [0, 1], vary={"hcg.candidate_pool": ["pool"]},
                     variants_only=True)
    assert [(r.method, r.seed, r.overrides) for r in runs] == [
        ("hcg,hcg.candidate_pool=pool", 0, ("hcg.candidate_pool=pool",)),
        ("hcg,hcg.candidate_pool=pool", 1, ("hcg.candidate_pool=pool",)),
    ]
    with pytest.raises(ValueError, match="variants_only needs --vary or --combine values"):
        plan_grid(tmp_path, ["T"], ["her"], [0], vary={"hcg.candidate_pool": ["pool"]}, variants_only=True)
    with pytest.raises(ValueError, match="variants_only"):
        plan_grid(tmp_path, ["T"], ["hcg"], [0], variants_only=True)
    script = [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path), "--tasks",
              "PointMassGoal-v0", "--methods", "hcg", "--seeds", "0", "--vary", "hcg.bound_mode=max", "--status"]
    out = subprocess.run([*script, "--variants-only"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert out.returncode == 0, out.stderr[-2000:]
    listed = [line.split()[0] for line in out.stdout.splitlines()[1:] if line.startswith("PointMassGoal-v0/")]
    assert listed == ["PointMassGoal-v0/hcg,hcg.bound_mode=max/seed0"]
    both = subprocess.run(script, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert "PointMassGoal-v0/hcg/seed0" in both.stdout
    bad = subprocess.run([*script[:7], "her", *script[8:], "--variants-only"], capture_output=True, text=True,
                         timeout=SUBPROCESS_TIMEOUT)
    assert bad.returncode != 0 and "--variants-only needs --vary or --combine values" in bad.stderr


def test_nice_runs_each_run_in_its_own_lowered_session(tmp_path):
    """``nice=`` lowers each run's nice value and, where the kernel has them, its session's autogroup,
    and leaves the grid's own session (the caller's terminal) as it was; the run's children inherit it.
    19, which any process may set, whatever nice value the test runs at."""
    from torchrl_hcg.utils.grid import run_grid
    from torchrl_hcg.utils.priority import autogroup_nice

    recipe = tmp_path / "fake_recipe.py"  # waits to be lowered, then records what it and a child see
    recipe.write_text(
        "import json, os, pathlib, subprocess, sys, time\n"
        "from torchrl_hcg.utils.priority import autogroup_nice\n"
        "d = [a.split('=', 1)[1] for a in sys.argv if a.startswith('logger.run_dir=')][0].strip(\"'\")\n"
        "t = time.time()\n"
        "lowered = lambda: os.getpriority(os.PRIO_PROCESS, 0) == 19 and autogroup_nice() in (None, 19)\n"
        "while not lowered() and time.time() - t < 30: time.sleep(0.05)\n"
        "child = subprocess.run([sys.executable, '-c', 'import os; print(os.getpriority(os.PRIO_PROCESS, 0))'],\n"
        "                       capture_output=True, text=True).stdout.strip()\n"
        "pathlib.Path(d, 'seen.json').write_text(json.dumps(dict(nice=os.getpriority(os.PRIO_PROCESS, 0),\n"
        "    leader=os.getsid(0) == os.getpid(), group=autogroup_nice(), child=int(child))))\n")
    runs = plan_grid(tmp_path / "g", ["T"], ["her"], [0])
    ours = (os.getpriority(os.PRIO_PROCESS, 0), autogroup_nice())
    result = run_grid(runs, recipe, nice=19, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert [r.method for r in result["ok"]] == ["her"]
    seen = json.loads((runs[0].run_dir / "seen.json").read_text())
    assert seen["nice"] == 19 and seen["child"] == 19
    assert seen["leader"]  # a session of its own, so its autogroup is not the caller's
    if ours[1] is not None and autogroup_writable():  # a kernel with scheduler autogroups (a new session's starts at 0)
        assert seen["group"] == 19
    assert (os.getpriority(os.PRIO_PROCESS, 0), autogroup_nice()) == ours  # the caller's session untouched
    with pytest.raises(ValueError, match="nice=20"):
        run_grid(runs, recipe, nice=20)


def test_nice_on_the_command_line_is_checked(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path),
                          "--nice", "25", "--status"], capture_output=True, text=True)
    assert out.returncode == 2 and "--nice 25: use an integer from 0 (normal priority) to 19" in out.stderr


def test_combine_plans_one_variant_with_every_override(tmp_path):
    """``--combine``: one variant setting several keys together (the pool arm's flat control),
    for the methods all its keys apply to; bad pairs are refused naming the flag; Figure 3 reads
    the folder as a value of its first key."""
    from torchrl_hcg.utils.grid import parse_combine
    from torchrl_hcg.utils.plotting import ablation_runs

    pairs = ["hcg.candidate_pool=pool", "hcg.weighting=flat"]
    runs = plan_grid(tmp_path, ["T"], ["her", "hcg"], [0, 1], variants_only=True, combine=pairs,
                     vary={"hcg.candidate_pool": ["pool"]})
    assert [(r.method, r.kind, r.seed, r.overrides) for r in runs] == [
        ("hcg,hcg.candidate_pool=pool", "hcg", 0, ("hcg.candidate_pool=pool",)),
        ("hcg,hcg.candidate_pool=pool,hcg.weighting=flat", "hcg", 0, tuple(pairs)),
        ("hcg,hcg.candidate_pool=pool", "hcg", 1, ("hcg.candidate_pool=pool",)),
        ("hcg,hcg.candidate_pool=pool,hcg.weighting=flat", "hcg", 1, tuple(pairs)),
    ]
    assert runs[1].run_dir == tmp_path / "T" / "hcg,hcg.candidate_pool=pool,hcg.weighting=flat" / "seed0"
    # a key of another method: no method takes both, refused
    with pytest.raises(ValueError, match=r"--combine hcg.weighting=flat ebp.energy=constant applies to none"):
        plan_grid(tmp_path, ["T"], ["hcg", "ebp"], [0], combine=["hcg.weighting=flat", "ebp.energy=constant"])
    # keys of no method section go with every method
    assert [r.method for r in plan_grid(tmp_path, ["T"], ["her"], [0], variants_only=True,
                                        combine=["trainer.batch_size=64", "seed_offset=1"])] == [
        "her,trainer.batch_size=64,seed_offset=1"]
    for bad in (["hcg.weighting"], ["hcg.weighting=flat,ratio"], ["=flat"]):
        with pytest.raises(ValueError, match="--combine expects KEY=VALUE pairs with one value each"):
            parse_combine(bad)
    assert parse_combine(["model.hidden=[512,512]", "hcg.weighting=flat"]) == ("model.hidden=[512,512]",
                                                                              "hcg.weighting=flat")
    with pytest.raises(ValueError, match="--combine sets 'hcg.weighting' twice"):
        parse_combine(["hcg.weighting=flat", "hcg.weighting=ratio"])
    # Figure 3 over hcg.candidate_pool: the combined folder is one more curve, named by its folder
    for m in ("hcg,hcg.candidate_pool=pool", "hcg,hcg.candidate_pool=pool,hcg.weighting=flat", "her"):
        (tmp_path / "T" / m / "seed0").mkdir(parents=True, exist_ok=True)
        (tmp_path / "T" / m / "seed0" / "metrics.jsonl").write_text(
            json.dumps({"env_steps": 1, "eval/success_rate": 0.5}) + "\n")
    assert list(ablation_runs(tmp_path, "hcg.candidate_pool")) == [
        ("T", "hcg candidate_pool=pool"), ("T", "hcg candidate_pool=pool,hcg.weighting=flat"), ("T", "her")]
    # the command line: --status lists the combined run; a bad pair is a usage error naming the flag
    script = [sys.executable, str(ROOT / "recipes" / "run_grid.py"), "--root", str(tmp_path / "g"), "--tasks",
              "PointMassGoal-v0", "--methods", "hcg", "--seeds", "0", "--variants-only", "--status", "--combine"]
    out = subprocess.run([*script, *pairs], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert out.returncode == 0, out.stderr[-2000:]
    listed = [line.split()[0] for line in out.stdout.splitlines() if line.startswith("PointMassGoal-v0/")]
    assert listed == ["PointMassGoal-v0/hcg,hcg.candidate_pool=pool,hcg.weighting=flat/seed0"]
    bad = subprocess.run([*script, "hcg.weighting"], capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert bad.returncode == 2 and "--combine expects KEY=VALUE pairs" in bad.stderr


def test_resume_command_of_a_preset_run_of_another_method_is_accepted(tmp_path):
    """preset=mrl sets replay.kind=her: the grid's resume of an HCG run under that preset
    repeats the run's own fields, so the recipe accepts it (before, it refused the resume:
    'replay.kind: her (from preset=mrl) (the run has hcg)')."""
    from helpers import recipe_config
    from omegaconf import OmegaConf

    from torchrl_hcg.trainers.checkpoint import CheckpointDir
    from torchrl_hcg.trainers.run import resolve_run
    from torchrl_hcg.utils.grid import run_command

    (run,) = plan_grid(tmp_path, ["FetchPush-v4"], ["hcg"], [1], vary={"hcg.lower_bound": ["false"]},
                       variants_only=True)
    user = ["preset=mrl", "threads=1", "trainer.batch_size=2000"]
    fresh = run_command(run, "r.py", user)[2:]
    assert "replay.kind=hcg" in fresh and "hcg.lower_bound=false" in fresh
    saved = recipe_config(*fresh)
    run.run_dir.mkdir(parents=True)
    OmegaConf.save(saved, run.run_dir / "config.yaml", resolve=True)
    CheckpointDir(run.run_dir).save(lambda gen: (gen / "trainer.pt").write_bytes(b"x"), {"epoch": 1})
    assert run.resumable

    again = run_command(run, "r.py", user)[2:]
    assert again[0] == f"resume='{run.run_dir}'" and "replay.kind=hcg" in again
    cfg, run_dir = resolve_run(recipe_config(*again), cli_overrides=again)
    assert run_dir == run.run_dir and cfg.replay.kind == "hcg" and cfg.hcg.lower_bound is False
    assert cfg.trainer.batch_size == 2000 and cfg.model.layer_norm is True

    # the bare resume plus the preset, as the grid sent it before, is still refused, naming the field
    bare = [again[0], *user]
    with pytest.raises(ValueError, match=r"replay\.kind: her \(from preset=mrl\) \(the run has hcg\)"):
        resolve_run(recipe_config(*bare), cli_overrides=bare)
