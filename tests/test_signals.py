"""A SIGTERM stops a run cleanly: torchrl_hcg.utils.signals, the recipe and the grid runner."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from torchrl_hcg.utils.signals import exit_on_termination

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_signal_becomes_exit_and_handlers_come_back(sig, code):
    before = signal.getsignal(sig)
    with pytest.raises(SystemExit) as stop, exit_on_termination():
        os.kill(os.getpid(), sig)
        time.sleep(5)  # the handler runs at the next bytecode; never reached
    assert stop.value.code == code
    assert signal.getsignal(sig) is before


def test_handlers_restored_after_a_quiet_block_and_untouched_off_the_main_thread():
    before = signal.getsignal(signal.SIGTERM)
    with exit_on_termination():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before
    seen = []

    def in_thread():
        with exit_on_termination():  # Python allows handlers in the main thread only: a no-op here
            seen.append(signal.getsignal(signal.SIGTERM))

    t = threading.Thread(target=in_thread)
    t.start()
    t.join()
    assert seen == [before]


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _wait_gone(pids, timeout=60.0) -> list[int]:
    end = time.time() + timeout
    while time.time() < end and any(_alive(p) for p in pids):
        time.sleep(0.5)
    return [p for p in pids if _alive(p)]


def _sigterm_when(proc: subprocess.Popen, ready: Path, timeout: float, poll: float, before, wait: float):
    """Waits (up to ``timeout`` s) until ``ready`` exists while ``proc`` runs, calls ``before()``,
    sends SIGTERM and returns ``(exit code, output, before's result)``; ``proc`` is killed if
    anything on the way fails."""
    try:
        end = time.time() + timeout
        while time.time() < end and not ready.exists():
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(poll)
        seen = before()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=wait)
        return rc, proc.stdout.read(), seen
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from /proc")
def test_sigterm_stops_the_recipe_and_its_env_workers(tmp_path):
    """kill PID of a 2-worker run: the recipe exits with 143, its MultiSyncCollector workers
    exit with it (before: orphans left running), the run lock is released and the run resumes."""
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "recipes" / "ddpg_hcg.py"), "env.name=PointMassGoal-v0", "replay.kind=her",
           "env.num_workers=2", "trainer.episodes_per_cycle=2", "trainer.cycles_per_epoch=2", "trainer.epochs=200",
           "trainer.batch_size=32", "model.hidden=[16]", "replay.size=20000", "logger.backends=[csv]",
           "logger.progress=false", f"logger.run_dir={run_dir}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    # an epoch done: the workers are running
    rc, out, workers = _sigterm_when(proc, run_dir / "checkpoint", 300, 0.5,
                                     lambda: [w for w in _children(proc.pid) if _alive(w)], wait=120)
    assert len(workers) >= 2, workers  # alive before the SIGTERM: the env workers (+ a resource tracker)
    assert rc == 143, out[-3000:]
    assert "SIGTERM received" in out
    assert _wait_gone(workers) == [], "env workers outlived their run"
    # the lock is free and the checkpoint loads: a second process may take the folder
    from torchrl_hcg.trainers.runlock import RunLock

    with RunLock(run_dir):
        pass
    assert (run_dir / "checkpoint").exists()


_FAKE_RECIPE = textwrap.dedent(r"""
    import os, signal, sys, time
    from pathlib import Path
    run_dir = next(a.split("=", 1)[1] for a in sys.argv if a.startswith("logger.run_dir=")).strip("'\"")  # hydra-quoted
    Path(run_dir, "pid").write_text(str(os.getpid()))
    def stop(signum, frame):
        Path(run_dir, "terminated").write_text("yes")
        sys.exit(143)
    signal.signal(signal.SIGTERM, stop)
    time.sleep(600)
""")


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads processes from /proc")
def test_sigterm_to_the_grid_terminates_its_running_run_and_starts_no_other(tmp_path):
    recipe = tmp_path / "fake_recipe.py"
    recipe.write_text(_FAKE_RECIPE)
    root = tmp_path / "grid"
    script = textwrap.dedent(f"""
        import logging, sys
        logging.basicConfig(level=logging.INFO)
        from torchrl_hcg.utils.grid import plan_grid, run_grid
        from torchrl_hcg.utils.signals import exit_on_termination
        runs = plan_grid({str(root)!r}, ["T"], ["her"], [0, 1])
        with exit_on_termination():
            run_grid(runs, {str(recipe)!r}, jobs=1)
    """)
    grid = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=ROOT)
    first = root / "T" / "her" / "seed0"
    rc, out, child = _sigterm_when(grid, first / "pid", 120, 0.2, lambda: int((first / "pid").read_text()), wait=60)
    assert rc == 143, out
    assert (first / "terminated").read_text() == "yes"  # the run got SIGTERM, not left running
    assert _wait_gone([child], timeout=10) == []
    assert not (first / "DONE.json").exists()  # a stopped run is not finished
    assert not (root / "T" / "her" / "seed1" / "pid").exists()  # and the next one never started
    assert "terminating 1 running run" in out
