"""A resumable grid of training runs: {tasks} × {methods} × {seeds}, in parallel processes."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

logger = logging.getLogger(__name__)

DONE = "DONE.json"


@dataclass(frozen=True)
class GridRun:
    task: str
    method: str
    seed: int
    run_dir: Path

    @property
    def done(self) -> bool:
        return (self.run_dir / DONE).exists()

    @property
    def resumable(self) -> bool:
        return (self.run_dir / "checkpoint" / "trainer.pt").exists() and (self.run_dir / "config.yaml").exists()


def plan_grid(root: str | os.PathLike, tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int]) -> list[GridRun]:
    """Every run of the grid, laid out as ``root/<task>/<method>/seed<k>`` (what
    :func:`~torchrl_hcg.utils.plotting.load_runs` reads).

    Examples:
        >>> [r.run_dir.as_posix() for r in plan_grid("g", ["T"], ["her"], [0, 1])]
        ['g/T/her/seed0', 'g/T/her/seed1']
    """
    root = Path(root)
    return [GridRun(t, m, int(s), root / t / m / f"seed{s}") for t in tasks for m in methods for s in seeds]


def run_command(run: GridRun, recipe: str | os.PathLike, overrides: Sequence[str] = ()) -> list[str]:
    """The recipe command of one run: fresh, or ``resume=`` when a checkpoint exists."""
    cmd = [sys.executable, str(recipe)]
    if run.resumable:
        cmd.append(f"resume={run.run_dir}")
    else:
        cmd += [f"env.name={run.task}", f"replay.kind={run.method}", f"seed={run.seed}", f"logger.run_dir={run.run_dir}"]
    return cmd + [*overrides, "logger.progress=false"]


def run_grid(
    runs: Sequence[GridRun],
    recipe: str | os.PathLike,
    *,
    overrides: Sequence[str] = (),
    jobs: int = 1,
    on_event: Callable[[str, GridRun], None] | None = None,
    env: dict | None = None,
) -> dict[str, list[GridRun]]:
    """Runs every unfinished run (``jobs`` at a time), resuming interrupted ones.

    A run is finished when its folder holds ``DONE.json`` (written after the recipe exits
    with status 0); finished runs are skipped, so a partly finished grid picks up where it
    stopped. Each run's stdout/stderr go to ``run_dir/grid.log``. Returns the runs by outcome.
    """
    todo = [r for r in runs if not r.done]
    result: dict[str, list[GridRun]] = {"skipped": [r for r in runs if r.done], "ok": [], "failed": []}
    event = on_event or (lambda what, run: logger.info("%s %s/%s/seed%d", what, run.task, run.method, run.seed))
    for r in result["skipped"]:
        event("skip", r)

    def one(run: GridRun) -> tuple[str, GridRun]:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        cmd = run_command(run, recipe, overrides)
        event("resume" if run.resumable else "start", run)
        t0 = time.time()
        with open(run.run_dir / "grid.log", "a") as log:
            rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        if rc == 0:
            (run.run_dir / DONE).write_text(json.dumps({"command": cmd, "seconds": time.time() - t0}))
            event("done", run)
            return "ok", run
        event(f"failed (exit {rc}, see {run.run_dir / 'grid.log'})", run)
        return "failed", run

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for outcome, run in pool.map(one, todo):
            result[outcome].append(run)
    return result
