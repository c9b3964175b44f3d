"""A resumable grid of training runs: {tasks} × {methods} × {seeds}, in parallel processes."""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from torchrl_hcg.utils.pinned_code import CODE, PinnedCode, check_run_code, record_run_code
from torchrl_hcg.utils.plotting import read_metrics, run_folder
from torchrl_hcg.utils.priority import lower_priority, valid_nice
from torchrl_hcg.utils.provenance import PROVENANCE

logger = logging.getLogger(__name__)

DONE = "DONE.json"
#: what :func:`export_runs` writes for a run exported before it finished
PROGRESS = "PROGRESS.json"
# what export_runs keeps of a run: its curves, its resolved config, the command, and the
# commit, CPU and versions of each process that trained it, the commit a pinned grid ran (--code)
EXPORT_FILES = ("metrics.jsonl", "metrics.csv", "config.yaml", DONE, PROVENANCE, CODE)
#: the exported files whose text may hold paths of the machine
_PATH_FILES = ("config.yaml", DONE, PROVENANCE)
ORDERS = ("seeds", "methods")  # plan_grid: seed by seed (every method at a seed first) | method by method


@dataclass(frozen=True)
class GridRun:
    """One run of a grid. ``method`` names the run's folder (``"hcg"``, or a variant such as
    ``"hcg,hcg.lipschitz=1"``); ``kind`` is its ``replay.kind``; ``overrides`` are the
    variant's extra hydra overrides."""

    task: str
    method: str
    seed: int
    run_dir: Path
    kind: str = ""
    overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.kind:
            object.__setattr__(self, "kind", self.method.split(",")[0])

    @property
    def done(self) -> bool:
        return (self.run_dir / DONE).exists()

    @property
    def resumable(self) -> bool:
        return (self.run_dir / "checkpoint" / "trainer.pt").exists() and (self.run_dir / "config.yaml").exists()


METHOD_SECTIONS = ("hcg", "ebp", "cher")


def applies_to(key: str, kind: str) -> bool:
    """Whether a config ``key`` concerns replay ``kind``: ``hcg.*`` keys only ``hcg``,
    ``ebp.*`` only ``ebp``, ``cher.*`` only ``cher``, any other key every kind.

    Examples:
        >>> applies_to("hcg.lipschitz", "her"), applies_to("trainer.batch_size", "her")
        (False, True)
    """
    section = key.split(".")[0]
    return section not in METHOD_SECTIONS or section == kind


def parse_vary(specs: Sequence[str]) -> dict[str, list[str]]:
    """``["hcg.lipschitz=1,5,20"]`` -> ``{"hcg.lipschitz": ["1", "5", "20"]}``.

    Examples:
        >>> parse_vary(["hcg.lipschitz=1,5", "hcg.num_clusters=16"])
        {'hcg.lipschitz': ['1', '5'], 'hcg.num_clusters': ['16']}
    """
    out: dict[str, list[str]] = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        vals = [v for v in values.split(",") if v]
        if not sep or not key or not vals:
            raise ValueError(f"--vary expects KEY=V1,V2,... (e.g. hcg.lipschitz=1,5,20); got {spec!r}")
        out[key] = vals
    return out


def parse_combine(pairs: Sequence[str]) -> tuple[str, ...]:
    """``["hcg.candidate_pool=pool", "hcg.weighting=flat"]``: the ``KEY=VALUE`` overrides of one
    combined variant, checked (one value each, no key twice; a comma only inside a hydra list
    or dict such as ``model.hidden=[512,512]``, not ``V1,V2`` as for ``--vary``).

    Examples:
        >>> parse_combine(["hcg.candidate_pool=pool", "hcg.weighting=flat"])
        ('hcg.candidate_pool=pool', 'hcg.weighting=flat')
        >>> try:
        ...     parse_combine(["hcg.weighting=flat,ratio"])
        ... except ValueError as err:
        ...     print(str(err).split(";")[1])
         got 'hcg.weighting=flat,ratio'
    """
    seen: set[str] = set()
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key or not value or ("," in value and value[0] not in "[{"):
            raise ValueError("--combine expects KEY=VALUE pairs with one value each "
                             f"(e.g. hcg.candidate_pool=pool hcg.weighting=flat); got {pair!r}")
        if key in seen:
            raise ValueError(f"--combine sets {key!r} twice: {list(pairs)}")
        seen.add(key)
    return tuple(pairs)


def plan_grid(
    root: str | os.PathLike,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    vary: Mapping[str, Sequence[str]] | None = None,
    order: str = "seeds",
    variants_only: bool = False,
    combine: Sequence[str] = (),
) -> list[GridRun]:
    """Every run of the grid, laid out as ``root/<task>/<method>/seed<k>`` (what
    :func:`~torchrl_hcg.utils.plotting.load_runs` reads).

    ``vary`` adds one-at-a-time ablation variants: for each ``key`` and each of its values,
    every method the key applies to (``hcg.*`` keys to ``hcg``, ``ebp.*`` to ``ebp``,
    ``cher.*`` to ``cher``, any other key to every method) gets a variant run in
    ``root/<task>/<method>,<key>=<value>/seed<k>``, next to the method's default run
    (``variants_only=True``: the variants alone, e.g. once the default runs are done elsewhere).
    ``combine`` (``KEY=VALUE`` pairs, :func:`parse_combine`) adds one variant that sets them all,
    for every method all its keys apply to, in ``root/<task>/<method>,<k1>=<v1>,<k2>=<v2>/seed<k>``
    (read by Figure 3 as a value of its first key).

    ``order="seeds"`` (default) lists every method variant at the first seed before any
    run at the next seed, so a grid stopped part way holds a like-for-like comparison
    at the seeds it reached; ``order="methods"`` lists all seeds of a method together.

    Examples:
        >>> [r.run_dir.as_posix() for r in plan_grid("g", ["T"], ["her", "hcg"], [0, 1])]
        ['g/T/her/seed0', 'g/T/hcg/seed0', 'g/T/her/seed1', 'g/T/hcg/seed1']
        >>> [r.run_dir.as_posix() for r in plan_grid("g", ["T"], ["her", "hcg"], [0, 1], order="methods")]
        ['g/T/her/seed0', 'g/T/her/seed1', 'g/T/hcg/seed0', 'g/T/hcg/seed1']
        >>> [(r.method, r.kind, r.overrides) for r in plan_grid("g", ["T"], ["her", "hcg"], [0],
        ...                                                     vary={"hcg.lipschitz": ["1"]})]
        [('her', 'her', ()), ('hcg', 'hcg', ()), ('hcg,hcg.lipschitz=1', 'hcg', ('hcg.lipschitz=1',))]
        >>> [r.method for r in plan_grid("g", ["T"], ["hcg"], [0], vary={"hcg.bound_mode": ["max"]},
        ...                              variants_only=True)]
        ['hcg,hcg.bound_mode=max']
        >>> [(r.method, r.overrides) for r in plan_grid("g", ["T"], ["her", "hcg"], [0], variants_only=True,
        ...                                              combine=["hcg.candidate_pool=pool", "hcg.weighting=flat"])]
        [('hcg,hcg.candidate_pool=pool,hcg.weighting=flat', ('hcg.candidate_pool=pool', 'hcg.weighting=flat'))]
    """
    if order not in ORDERS:
        raise ValueError(f"plan_grid order must be one of {ORDERS}, got {order!r}")
    variants: list[tuple[str, str, tuple[str, ...]]] = [] if variants_only else [(m, m, ()) for m in methods]
    for key, values in (vary or {}).items():
        for m in methods:
            if applies_to(key, m):
                variants += [(f"{m},{key}={v}", m, (f"{key}={v}",)) for v in values]
    pairs = parse_combine(combine)
    if pairs:
        keys = [p.partition("=")[0] for p in pairs]
        applied = [m for m in methods if all(applies_to(k, m) for k in keys)]
        if not applied:
            raise ValueError(f"--combine {' '.join(pairs)} applies to none of the methods {list(methods)}")
        variants += [(",".join([m, *pairs]), m, pairs) for m in applied]
    if variants_only and not variants:
        raise ValueError("variants_only needs --vary or --combine values that apply to one of the methods "
                         f"{list(methods)}, got {dict(vary or {})}")
    if order == "seeds":
        cells = [(t, v, s) for t in tasks for s in seeds for v in variants]
    else:
        cells = [(t, v, s) for t in tasks for v in variants for s in seeds]
    return [
        GridRun(t, label, int(s), run_folder(root, t, label, s), kind, extra) for t, (label, kind, extra), s in cells
    ]


def busy_cores(threads: int, num_workers: int, collection: str = "sync") -> int:
    """The cores one training run keeps busy most of the time: in the synchronous loop the
    learner's ``threads`` (its updates dominate; the env workers step while it waits);
    ``overlap`` runs the workers beside the learner, so their processes add up.

    Examples:
        >>> busy_cores(2, 2), busy_cores(1, 2), busy_cores(2, 2, "overlap"), busy_cores(1, 1, "overlap")
        (2, 1, 4, 2)
    """
    if collection == "overlap":
        return int(threads) + max(int(num_workers), 1)
    return max(int(threads), 1)


def auto_jobs(cores: int, per_run: int) -> int:
    """How many runs of ``per_run`` busy cores fit on ``cores`` without oversubscription
    (at least one). Two paper-scale runs (2 learner threads, 2 env workers) on 2 cores kept
    28 of 60 solo-minutes an hour (docs/lab-notes.md §9), so a grid runs no more than fit.

    Examples:
        >>> auto_jobs(2, 2), auto_jobs(16, 2), auto_jobs(2, 4)
        (1, 8, 1)
    """
    return max(1, int(cores) // max(1, int(per_run)))


def _rows(run: GridRun) -> list[dict]:
    """The run's logged epochs (``metrics.jsonl``), ``[]`` before its first."""
    path = run.run_dir / "metrics.jsonl"
    return read_metrics(path) if path.exists() else []


def finished_runs(root: str | os.PathLike) -> list[GridRun]:
    """Every finished run (a ``DONE.json``) under ``root/<task>/<method>/seed<k>``, whatever
    grid started it: the references :func:`estimate_minutes_left` may go by.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "T" / "her" / "seed3").mkdir(parents=True)
        >>> _ = (root / "T" / "her" / "seed3" / DONE).write_text("{}")
        >>> [(r.task, r.method, r.seed) for r in finished_runs(root)]
        [('T', 'her', 3)]
    """
    out = []
    for done in sorted(Path(root).glob(f"*/*/seed*/{DONE}")):
        seed = done.parent.name[len("seed"):]
        if seed.isdigit():
            out.append(GridRun(done.parent.parent.parent.name, done.parent.parent.name, int(seed), done.parent))
    return out


def _reference(rows: Sequence[Mapping]) -> tuple[float, float] | None:
    """(minutes, env steps) of a finished run's whole length. With every epoch's
    ``time/epoch_s`` logged the minutes are the median minutes per env step over its epochs
    times its steps, so epochs slowed by another process beside it (or a long resume) do not
    inflate the estimate; otherwise its final ``wall_time``."""
    if not rows or "wall_time" not in rows[-1] or not rows[-1].get("env_steps"):
        return None
    steps = float(rows[-1]["env_steps"])
    rates, prev = [], 0.0
    for row in rows:
        dsteps = float(row.get("env_steps", 0.0)) - prev
        prev = float(row.get("env_steps", 0.0))
        if "time/epoch_s" not in row or dsteps <= 0:
            rates = []
            break
        rates.append(row["time/epoch_s"] / 60 / dsteps)
    if rates:
        return statistics.median(rates) * steps, steps
    return rows[-1]["wall_time"] / 60, steps


def estimate_minutes_left(runs: Sequence[GridRun], references: Sequence[GridRun] = ()
                          ) -> list[tuple[float | None, bool]]:
    """Per run of ``runs``: its estimated minutes left and whether the estimate comes from
    other runs than its own task and method (``(None, False)``: nothing to go by; a finished
    run: ``(0.0, False)``).

    The estimate goes by the finished runs of the same task and method among ``runs`` and
    ``references`` (else the method's runs on other tasks, else, for an ablation variant,
    its base method's): their mean length in minutes (see :func:`_reference`: median epoch
    times when logged) times the share of their mean env steps the run has still to go.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> done, todo = plan_grid(root, ["T"], ["her"], [0, 1])
        >>> done.run_dir.mkdir(parents=True)
        >>> rows = [{"env_steps": 100, "time/epoch_s": 600, "wall_time": 600},
        ...         {"env_steps": 200, "time/epoch_s": 3000, "wall_time": 3600},  # beside another run
        ...         {"env_steps": 300, "time/epoch_s": 600, "wall_time": 4200}]
        >>> _ = (done.run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\\n" for r in rows))
        >>> _ = (done.run_dir / DONE).write_text("{}")
        >>> estimate_minutes_left([done, todo])  # 10 min an epoch (the median), 3 epochs to go
        [(0.0, False), (30.0, False)]
    """
    return _estimates(runs, [_rows(run) for run in runs], references)


def _estimates(runs: Sequence[GridRun], rows: Sequence[list[dict]], references: Sequence[GridRun]
               ) -> list[tuple[float | None, bool]]:
    """:func:`estimate_minutes_left` with each run's logged ``rows`` already read."""
    logged = {run.run_dir.resolve(): r for run, r in zip(runs, rows)}
    finished: dict[tuple[str, str], list[tuple[float, float]]] = {}
    counted = set()  # a reference that is also one of the runs counts once
    for run in [*runs, *references]:
        key = run.run_dir.resolve()
        if not run.done or key in counted:
            continue
        counted.add(key)
        ref = _reference(logged[key] if key in logged else _rows(run))
        if ref is not None:
            finished.setdefault((run.task, run.method), []).append(ref)

    def on_any_task(method: str) -> list[tuple[float, float]]:
        return [m for (_, meth), ms in finished.items() if meth == method for m in ms]

    out: list[tuple[float | None, bool]] = []
    for run, run_rows in zip(runs, rows):
        if run.done:
            out.append((0.0, False))
            continue
        same = finished.get((run.task, run.method))
        base = run.method.split(",")[0]  # an ablation variant goes by its method's runs
        ref = same or on_any_task(run.method) or finished.get((run.task, base)) or on_any_task(base)
        if not ref:
            out.append((None, False))
            continue
        ref_min = sum(m for m, _ in ref) / len(ref)
        ref_steps = sum(n for _, n in ref) / len(ref)
        steps = run_rows[-1].get("env_steps", 0.0) if run_rows else 0.0
        out.append((ref_min * max(0.0, 1.0 - steps / ref_steps), not same))
    return out


def grid_status(runs: Sequence[GridRun], *, jobs: int = 1, references: Sequence[GridRun] = ()) -> list[str]:
    """One line per run: ``done``, ``partial`` (a checkpoint to resume from), ``started``
    (a folder, no checkpoint yet) or ``todo``, with its last logged env steps, evaluation
    success and wall-clock, for watching a long grid (``run_grid.py --status``).

    The ``left min`` column is :func:`estimate_minutes_left` (``references``: finished runs
    outside ``runs`` to go by, e.g. :func:`finished_runs` of the root). It is marked ``*``
    when only the method's runs on other tasks (or, for an ablation variant, its base
    method's runs) are there to go by, and ``?`` with none. A last line sums the estimate,
    also divided by ``jobs`` runs at a time.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> for line in grid_status(plan_grid(root, ["T"], ["her"], [0])): print(line)
        run         state     env steps  success  wall min  left min
        T/her/seed0 todo              -        -         -         ?
        left: ? (no finished run of her to go by)
    """
    names = [f"{run.task}/{run.method}/seed{run.seed}" for run in runs]
    rows = [_rows(run) for run in runs]
    last = [r[-1] if r else {} for r in rows]
    estimates = _estimates(runs, rows, references)
    w = max([3, *map(len, names)])
    lines = [f"{'run':<{w}} {'state':<8} {'env steps':>10} {'success':>8} {'wall min':>9} {'left min':>9}"]
    total, unknown, marked = 0.0, [], False
    for run, name, row, (est, other) in zip(runs, names, last, estimates):
        state = "done" if run.done else "partial" if run.resumable else "started" if run.run_dir.exists() else "todo"
        steps = f"{int(row['env_steps']):,}" if "env_steps" in row else "-"
        success = f"{row['eval/success_rate']:.2f}" if row.get("eval/success_rate") is not None else "-"
        wall = f"{row['wall_time'] / 60:.1f}" if "wall_time" in row else "-"
        if run.done:
            left = "0"
        elif est is None:
            left = "?"
            unknown.append(run.method)
        else:
            total += est
            marked = marked or other
            left = f"{est:.0f}" + ("*" if other else "")
        lines.append(f"{name:<{w}} {state:<8} {steps:>10} {success:>8} {wall:>9} {left:>9}")
    if unknown:
        missing = ", ".join(sorted(set(unknown)))
        lines.append(f"left: ? (no finished run of {missing} to go by)")
    else:
        lines.append(f"left: about {total / 60:.1f} run-hours, {total / 60 / max(1, jobs):.1f} h at {jobs} at a time"
                     + (" (* estimated from other tasks or the base method)" if marked else ""))
    return lines


def _quote(path: os.PathLike | str) -> str:
    """A path as a quoted hydra override value (variant folders hold ``,`` and ``=``)."""
    return "'" + str(path).replace("\\", "\\\\").replace("'", "\\'") + "'"


def run_command(run: GridRun, recipe: str | os.PathLike, overrides: Sequence[str] = ()) -> list[str]:
    """The recipe command of one run: fresh, or ``resume=`` when a checkpoint exists.

    A resume repeats the run's own fields (task, replay kind, seed, variant overrides), which
    the recipe accepts as unchanged: without them a preset among ``overrides`` that sets one
    of them (``preset=mrl`` sets ``replay.kind=her``) would be refused as a change of the run.

    Examples:
        >>> run = GridRun("T", "hcg,hcg.lower_bound=false", 0, Path("g/T/x/seed0"), "hcg", ("hcg.lower_bound=false",))
        >>> run_command(run, "r.py", ["preset=mrl"])[2:6]
        ['env.name=T', 'replay.kind=hcg', 'seed=0', 'hcg.lower_bound=false']
        >>> run_command(run, "r.py", ["preset=mrl"])[6:]
        ["logger.run_dir='g/T/x/seed0'", 'preset=mrl', 'logger.progress=false']
    """
    resumable = run.resumable  # read once: a checkpoint written in between must not drop both paths
    cmd = [sys.executable, str(recipe)]
    if resumable:
        cmd.append(f"resume={_quote(run.run_dir)}")
    own = [f"env.name={run.task}", f"replay.kind={run.kind}", f"seed={run.seed}", *run.overrides]
    if not resumable:
        own.append(f"logger.run_dir={_quote(run.run_dir)}")
    return cmd + own + [*overrides, "logger.progress=false"]


_ABS_PATH = re.compile(r"(?<![\w.~])/(?:[\w.,=+@-]+/)*[\w.,=+@-]+")
#: folders a project-relative path starts with, to cut a path of another checkout at
_ANCHORS = ("recipes", "runs", ".venv", "docs", "benchmarks", "multirun", "outputs")


def portable_paths(text: str, root: str | os.PathLike | None = None) -> str:
    """``text`` with every absolute path made machine-independent: relative to ``root`` (the
    current directory by default) when under it, else cut at its last project folder
    (``recipes/``, ``runs/``, ``.venv/``, ...) when it has one (a frozen clone elsewhere),
    else reduced to its last two parts. Committed run folders carry no path of the machine.

    Examples:
        >>> import tempfile
        >>> root, other = (Path(tempfile.mkdtemp()).resolve() for _ in range(2))  # this repo, another checkout
        >>> portable_paths(f"run_dir: {root}/runs/g/T/her/seed0", root=root)
        'run_dir: runs/g/T/her/seed0'
        >>> portable_paths(f'["{root}/.venv/bin/python", "{other}/recipes/ddpg_hcg.py", "seed=0"]', root)
        '[".venv/bin/python", "recipes/ddpg_hcg.py", "seed=0"]'
    """
    base = Path(root if root is not None else os.getcwd()).resolve()

    def fix(match: re.Match) -> str:
        path = Path(match.group(0))
        try:
            return path.relative_to(base).as_posix()
        except ValueError:
            pass
        parts = path.parts
        for i in range(len(parts) - 1, 0, -1):
            if parts[i] in _ANCHORS:
                return Path(*parts[i:]).as_posix()
        return Path(*parts[-2:]).as_posix() if len(parts) > 2 else path.name

    return _ABS_PATH.sub(fix, text)


def export_runs(
    runs: Sequence[GridRun], dest: str | os.PathLike, *, unfinished: bool = False, note: str | None = None
) -> list[Path]:
    """Copies the small files of every finished run (``EXPORT_FILES``: metrics, resolved
    config, ``DONE.json`` with the command and seconds, ``provenance.jsonl`` with the commit,
    CPU and versions of each training process) into ``dest/<task>/<method>/seed<k>``, leaving
    out checkpoints (hundreds of MB, the replay buffer) and logger folders. Paths of the
    machine in the copied text become relative (:func:`portable_paths`).

    ``dest`` is a folder to commit: :func:`~torchrl_hcg.utils.plotting.load_runs` and
    ``recipes/plot_results.py`` read it like a grid root, and a grid pointed at it skips its
    runs as finished. With ``unfinished``, a run that has logged an epoch but not finished is
    exported too, with ``PROGRESS.json`` (``finished: false``, the epochs and env steps
    logged, the last success) in place of ``DONE.json``: a long run's curve so far (a grid
    pointed at ``dest`` cannot resume it, it has no checkpoint, and refuses to start it over
    its metrics). A run already in ``dest`` is replaced; once finished, its ``PROGRESS.json``
    goes. ``note`` (the frozen tag the grid ran, the machine of a run older than
    ``provenance.jsonl``, ...) is stored as ``"note"`` in each exported ``DONE.json`` or
    ``PROGRESS.json``. Returns the destination folders written.

    Examples:
        >>> import tempfile
        >>> src, dst = tempfile.mkdtemp(), tempfile.mkdtemp()
        >>> done, todo = plan_grid(src, ["T"], ["her"], [0, 1])
        >>> done.run_dir.mkdir(parents=True)
        >>> for name in EXPORT_FILES + ("checkpoint",):
        ...     _ = (done.run_dir / name).write_text("{}")
        >>> [p.relative_to(dst).as_posix() for p in export_runs([done, todo], dst)]
        ['T/her/seed0']
        >>> sorted(p.name for p in (Path(dst) / "T" / "her" / "seed0").iterdir())
        ['CODE.json', 'DONE.json', 'config.yaml', 'metrics.csv', 'metrics.jsonl', 'provenance.jsonl']
    """
    written = []
    for run in runs:
        evals = []
        if not run.done:
            if not unfinished or not (run.run_dir / "metrics.jsonl").exists():
                continue
            evals = [r for r in read_metrics(run.run_dir / "metrics.jsonl") if "eval/success_rate" in r]
            if not evals:
                continue
        out = run_folder(dest, run.task, run.method, run.seed)
        out.mkdir(parents=True, exist_ok=True)
        for name in EXPORT_FILES:
            if (run.run_dir / name).exists():
                shutil.copy2(run.run_dir / name, out / name)
                if name in _PATH_FILES:  # commands and run folders: no machine paths
                    (out / name).write_text(portable_paths((out / name).read_text()))
            elif (out / name).exists():
                (out / name).unlink()  # left from an earlier export of this run
        if run.done:
            (out / PROGRESS).unlink(missing_ok=True)
            if note is not None:
                info = json.loads((out / DONE).read_text())
                (out / DONE).write_text(json.dumps({**info, "note": note}, indent=1) + "\n")
        else:
            last = evals[-1]
            info = {"finished": False, "epochs": len(evals), "env_steps": int(last.get("env_steps", 0)),
                    "success_rate": last["eval/success_rate"], **({"note": note} if note is not None else {})}
            (out / PROGRESS).write_text(json.dumps(info, indent=1) + "\n")
        written.append(out)
    return written


def run_grid(
    runs: Sequence[GridRun],
    recipe: str | os.PathLike,
    *,
    overrides: Sequence[str] = (),
    jobs: int = 1,
    on_event: Callable[[str, GridRun], None] | None = None,
    env: dict | None = None,
    stop_timeout: float = 120.0,
    grid_command: Sequence[str] | None = None,
    deadline: float | None = None,
    estimate: Callable[[GridRun], float | None] | None = None,
    code: PinnedCode | None = None,
    nice: int | None = None,
) -> dict[str, list[GridRun]]:
    """Runs every unfinished run (``jobs`` at a time), resuming interrupted ones.

    With ``nice`` (0-19), every run is started in a session of its own and run at that
    priority, its session's scheduler autogroup included
    (:func:`~torchrl_hcg.utils.priority.lower_priority`), so that it yields the CPU to the
    processes of other sessions too, which ``nice -n 19`` alone does not do where the kernel
    has autogroups.

    With a ``deadline`` (a ``time.time()``), a run is started only if ``estimate(run)``
    (its minutes left, asked when its turn comes, e.g. from :func:`estimate_minutes_left`)
    ends before it; a run that would not is left untouched (``"deferred"``) and the grid
    goes on to the next one, which may be shorter. A run with no estimate (``None``) is
    started. For machines that are taken back at a known time (a session, a batch job's
    time limit), where a run cut short loses its work with the machine.

    With ``code`` (:func:`~torchrl_hcg.utils.pinned_code.pin_code`), every run executes that
    clone's ``torchrl_hcg`` (first on ``PYTHONPATH``; pass the clone's recipe as ``recipe``),
    records the commit in ``CODE.json`` and ``DONE.json``, and a run started from another
    commit, or without one, is not resumed ("failed", with the reason); without ``code`` a run
    that recorded a commit is not resumed either (:func:`~torchrl_hcg.utils.pinned_code.check_run_code`).

    A run is finished when its folder holds ``DONE.json`` (written after the recipe exits
    with status 0); finished runs are skipped, so a partly finished grid picks up where it
    stopped. Each run's stdout/stderr go to ``run_dir/grid.log``. ``DONE.json`` holds the
    recipe command of the run's last process, its seconds, and ``grid_command`` (the command
    that runs the whole grid again, when given). Returns the runs by outcome.

    If the grid is stopped (an exception in the calling thread: ``KeyboardInterrupt``, or the
    ``SystemExit`` that :func:`~torchrl_hcg.utils.signals.exit_on_termination` makes of a
    SIGTERM), every running run is sent SIGTERM (killed after ``stop_timeout`` seconds), no
    other run starts, and the exception goes on; a stopped run resumes from its last
    checkpoint when the grid is started again.
    """
    if deadline is not None and estimate is None:
        raise ValueError("run_grid(deadline=...) needs estimate=, the minutes a run has left")
    if nice is not None and not valid_nice(nice):
        raise ValueError(f"run_grid(nice={nice!r}): use an integer from 0 (normal priority) to 19 (idle CPU only)")
    todo = [r for r in runs if not r.done]
    result: dict[str, list[GridRun]] = {"skipped": [r for r in runs if r.done], "ok": [], "failed": [],
                                        "deferred": []}
    finished = [len(result["skipped"])]

    def default_event(what: str, run: GridRun) -> None:
        if what == "done" or what.startswith("failed"):
            finished[0] += 1
        logger.info("[%d/%d] %s %s/%s/seed%d", finished[0], len(runs), what, run.task, run.method, run.seed)

    event = on_event or default_event
    for r in result["skipped"]:
        event("skip", r)

    live: set[subprocess.Popen] = set()  # the runs' processes, stopped with the grid
    live_lock = threading.Lock()
    stopping = threading.Event()

    def one(run: GridRun) -> tuple[str, GridRun]:
        if deadline is not None:
            left = (deadline - time.time()) / 60
            need = estimate(run)
            if need is not None and need > left:
                event(f"deferred (about {need:.0f} min to go, {max(0.0, left):.0f} min before the deadline)", run)
                return "deferred", run
            if need is None:
                logger.info("no estimate for %s/%s/seed%d: started (%.0f min before the deadline)",
                            run.task, run.method, run.seed, left)
        problem = check_run_code(run.run_dir, code.commit if code is not None else None)
        if problem is not None:
            event(f"failed ({problem})", run)
            return "failed", run
        run.run_dir.mkdir(parents=True, exist_ok=True)
        if code is not None:
            record_run_code(run.run_dir, code)
        cmd = run_command(run, recipe, overrides)
        event("resume" if run.resumable else "start", run)
        t0 = time.time()
        with open(run.run_dir / "grid.log", "a") as log:
            with live_lock:
                if stopping.is_set():
                    return "failed", run
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                        env=code.env(env) if code is not None else env,
                                        start_new_session=nice is not None)
                live.add(proc)
            if nice is not None:  # before its env workers start (python and torch take >= 1 s to import)
                try:
                    lower_priority(nice, pid=proc.pid, field="nice")
                except OSError as err:  # it exited already; its exit status says why
                    logger.warning("could not lower the priority of %s/%s/seed%d (%s)", run.task, run.method,
                                   run.seed, err)
            try:
                rc = proc.wait()
            finally:
                with live_lock:
                    live.discard(proc)
        if rc == 0:
            done = {"command": cmd, "seconds": time.time() - t0}
            if grid_command is not None:
                done["grid_command"] = list(grid_command)
            if code is not None:
                done["code"] = {"commit": code.commit, "ref": code.ref}
            (run.run_dir / DONE).write_text(json.dumps(done))
            event("done", run)
            return "ok", run
        event(f"failed (exit {rc}, see {run.run_dir / 'grid.log'})", run)
        return "failed", run

    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    try:
        for outcome, run in pool.map(one, todo):
            result[outcome].append(run)
    except BaseException:  # SystemExit from a SIGTERM (exit_on_termination), KeyboardInterrupt, ...
        stopping.set()  # no new run starts
        with live_lock:
            running = list(live)
        logger.warning("grid stopping: terminating %d running run(s); each keeps its last checkpoint", len(running))
        for proc in running:
            proc.terminate()  # the recipe turns SIGTERM into a clean exit (env workers shut down)
        for proc in running:
            try:
                proc.wait(timeout=stop_timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return result
