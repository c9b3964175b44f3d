"""Success-rate plots of a run (matplotlib, no display needed)."""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path


def plot_success(
    rows: Sequence[dict],
    path: str | os.PathLike,
    *,
    x: str = "env_steps",
    y: str = "eval/success_rate",
    title: str = "",
) -> Path:
    """Writes a PNG of ``y`` against ``x`` from logged metric rows and returns its path.

    Examples:
        >>> import tempfile, os
        >>> p = plot_success([{"env_steps": 0, "eval/success_rate": 0.1},
        ...                   {"env_steps": 10, "eval/success_rate": 0.6}],
        ...                  os.path.join(tempfile.mkdtemp(), "s.png"))
        >>> p.exists()
        True
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r[x], r[y]) for r in rows if r.get(x) is not None and r.get(y) is not None]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if pts:
        xs, ys = zip(*pts)
        ax.plot(xs, ys, marker="o", ms=3)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The rows of one run's ``metrics.jsonl``, up to a last line still being written
    (a run in progress), which is left out."""
    import json

    rows = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def run_folder(root: str | os.PathLike, task: str, method: str, seed: int) -> Path:
    """``root/<task>/<method>/seed<k>``: where a run of a grid, an export or a control
    lives, the layout :func:`load_runs` reads.

    Examples:
        >>> run_folder("g", "T", "her", 2).as_posix()
        'g/T/her/seed2'
    """
    return Path(root) / task / method / f"seed{seed}"


def _as_roots(root: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """One run root or several, as a list of paths."""
    return [Path(root)] if isinstance(root, (str, os.PathLike)) else [Path(r) for r in root]


def load_runs(
    root: str | os.PathLike | Sequence[str | os.PathLike], seeds: Sequence[int] | None = None
) -> dict[tuple[str, str], list[list[dict]]]:
    """Reads ``root/<task>/<method>/<seed>/metrics.jsonl`` into ``{(task, method): [rows per seed]}``;
    with ``seeds``, only the folders ``seed<k>`` for those ``k``. ``root`` may be several
    folders (e.g. finished runs and partial exports): their runs are pooled, and a
    ``<task>/<method>/<seed>`` found under two of them is an error.

    Raises:
        ValueError: the same run under two roots.
    """
    roots = _as_roots(root)
    runs: dict[tuple[str, str], list[list[dict]]] = {}
    keep = None if seeds is None else {f"seed{k}" for k in seeds}
    seen: dict[tuple[str, str, str], Path] = {}
    for r in roots:
        for path in sorted(r.glob("*/*/*/metrics.jsonl")):
            task, method, seed = path.parts[-4], path.parts[-3], path.parts[-2]
            if keep is not None and seed not in keep:
                continue
            if (task, method, seed) in seen:
                raise ValueError(f"run {task}/{method}/{seed} is under two roots: {seen[task, method, seed].parent} "
                                 f"and {path.parent}; give one of them.")
            seen[task, method, seed] = path
            rows = read_metrics(path)
            if rows:
                runs.setdefault((task, method), []).append(rows)
    return runs


def curve_stats(
    seeds: Sequence[Sequence[dict]], *, x: str = "env_steps", y: str = "eval/success_rate", max_x: float | None = None
):
    """Median and standard deviation over seeds at the x values all seeds reached."""
    import numpy as np

    common = None
    for rows in seeds:
        xs = {r[x] for r in rows if r.get(y) is not None and (max_x is None or r[x] <= max_x)}
        common = xs if common is None else common & xs
    xs = np.array(sorted(common or []))
    table = (
        np.array([[next(r[y] for r in rows if r[x] == v) for v in xs] for rows in seeds])
        if len(xs)
        else np.zeros((len(seeds), 0))
    )
    return xs, np.median(table, 0) if len(xs) else xs, table.std(0) if len(xs) else xs, table


def _panel(ax, curves, *, x: str, y: str, max_x: float | None, title: str,
           ylabel: str = "median success rate", ylim: tuple[float, float] | None = (-0.02, 1.02)) -> int:
    drawn = 0
    for label, seeds in curves:
        seeds = [rows for rows in seeds if any(r.get(y) is not None for r in rows)]
        xs, med, std, _ = curve_stats(seeds, x=x, y=y, max_x=max_x)
        if not len(xs):
            continue
        line, = ax.plot(xs, med, label=f"{label} ({len(seeds)} seed{'' if len(seeds) == 1 else 's'})")
        ax.fill_between(xs, med - std, med + std, color=line.get_color(), alpha=0.2)
        drawn += 1
    from matplotlib.ticker import EngFormatter

    ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 100k, not 100000 (labels overlap)
    ax.set_title(title)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(loc="upper left", fontsize=8)
    return drawn


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_curves(
    runs: dict[tuple[str, str], list[list[dict]]],
    path: str | os.PathLike,
    *,
    x: str = "env_steps",
    y: str = "eval/success_rate",
    max_x: float | None = None,
    title_suffix: str = "",
) -> Path:
    """Figure 2 of the paper: median success rate against env steps with a one-std band,
    one panel per task, one line per method (over the seeds each method has), in the
    order of ``runs``.

    Examples:
        >>> import tempfile, os
        >>> rows = [{"env_steps": s, "eval/success_rate": s / 20} for s in (5, 10, 20)]
        >>> p = plot_curves({("Task", "her"): [rows, rows]}, os.path.join(tempfile.mkdtemp(), "f.png"))
        >>> p.exists()
        True
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for t, _ in runs})
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(5 * max(1, len(tasks)), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        curves = [(method, seeds) for (t, method), seeds in runs.items() if t == task]
        _panel(ax, curves, x=x, y=y, max_x=max_x, title=task + title_suffix)
    return _save(fig, path)


def plot_metrics(
    runs: dict[tuple[str, str], list[list[dict]]],
    keys: Sequence[str],
    path: str | os.PathLike,
    *,
    x: str = "env_steps",
    max_x: float | None = None,
) -> Path:
    """Any logged metrics against env steps: one row of panels per key, one column per
    task, one line per method with its median over seeds and a one-std band. Methods
    that do not log a key (HER has no ``hcg/...`` diagnostics) are left out of its panels.

    Raises:
        ValueError: if no run logs one of ``keys`` (the message names the key and lists
            the keys the runs do log).

    Examples:
        >>> import tempfile, os
        >>> rows = [{"env_steps": s, "hcg/entropy_p_he": 3.0 + s / 100} for s in (5, 10, 20)]
        >>> p = plot_metrics({("Task", "hcg"): [rows]}, ["hcg/entropy_p_he"], os.path.join(tempfile.mkdtemp(), "m.png"))
        >>> p.exists()
        True
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logged = {k for seeds in runs.values() for rows in seeds for r in rows for k in r}
    missing = [k for k in keys if k not in logged]
    if missing or not keys:
        raise ValueError(f"no run logs the metric(s) {missing or list(keys)}; logged keys: {sorted(logged)}")
    tasks = sorted({t for t, _ in runs})
    fig, axes = plt.subplots(len(keys), len(tasks), figsize=(5 * len(tasks), 3.4 * len(keys)), squeeze=False)
    for row, key in zip(axes, keys):
        for ax, task in zip(row, tasks):
            curves = [(method, seeds) for (t, method), seeds in runs.items() if t == task]
            _panel(ax, curves, x=x, y=key, max_x=max_x, title=f"{task}: {key}", ylabel=key, ylim=None)
    return _save(fig, path)


def _config_value(run_dir: Path, key: str):
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run_dir / "config.yaml")
    return OmegaConf.select(cfg, key)


def ablation_runs(
    root: str | os.PathLike | Sequence[str | os.PathLike],
    key: str,
    *,
    base: str = "hcg",
    references: Sequence[str] = ("her",),
    runs: dict[tuple[str, str], list[list[dict]]] | None = None,
) -> dict[tuple[str, str], list[list[dict]]]:
    r"""The runs of a one-at-a-time ablation over ``key`` (the folders
    :func:`~torchrl_hcg.utils.grid.plan_grid` writes with ``vary``): ``<base>,<key>=<v>``
    variants and the ``base`` run itself (labelled with the value its ``config.yaml``
    holds, marked "default"), ordered by value, followed by the ``references`` methods.
    Only tasks with at least one variant are kept (a task where only the base and the
    references ran has nothing ablated). ``runs`` is :func:`load_runs` of ``root`` when
    the caller has read it already; ``root`` may be several folders, as for :func:`load_runs`.

    Examples:
        >>> import json, os, tempfile
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp())
        >>> for m in ("hcg,hcg.lipschitz=20", "hcg,hcg.lipschitz=1", "her"):
        ...     (root / "T" / m / "seed0").mkdir(parents=True)
        ...     _ = (root / "T" / m / "seed0" / "metrics.jsonl").write_text(
        ...         json.dumps({"env_steps": 1, "eval/success_rate": 0.5}) + "\n")
        >>> list(ablation_runs(root, "hcg.lipschitz"))
        [('T', 'hcg lipschitz=1'), ('T', 'hcg lipschitz=20'), ('T', 'her')]
    """
    roots = _as_roots(root)
    runs = load_runs(roots) if runs is None else runs
    short = key.split(".")[-1]
    found: list[tuple[tuple, tuple[str, str], list[list[dict]]]] = []
    ablated = {task for task, method in runs if method.startswith(f"{base},{key}=")}
    for (task, method), seeds in runs.items():
        if task not in ablated:
            continue
        if method.startswith(f"{base},{key}="):
            value, note = method.split("=", 1)[1], ""
        elif method == base:
            cfgs = sorted(p for r in roots for p in (r / task / method).glob("*/config.yaml"))
            value = _config_value(cfgs[0].parent, key) if cfgs else None
            if value is None:
                continue
            note = " (default)"
        else:
            continue
        try:  # numeric values in numeric order, then any others by name
            order: tuple = (task, 0, float(str(value)), "")
        except ValueError:
            order = (task, 1, 0.0, str(value))
        found.append((order, (task, f"{base} {short}={value}{note}"), seeds))
    found.sort(key=lambda item: item[0])
    out = {label: seeds for _, label, seeds in found}
    for (task, method), seeds in runs.items():
        if method in references and any(t == task for t, _ in out):
            out[(task, method)] = seeds
    return out


def plot_ablation(
    root: str | os.PathLike | Sequence[str | os.PathLike],
    keys: Sequence[str],
    path: str | os.PathLike,
    *,
    base: str = "hcg",
    references: Sequence[str] = ("her",),
    max_x: float | None = None,
    runs: dict[tuple[str, str], list[list[dict]]] | None = None,
) -> Path:
    """Figure 3 of the paper: one row of panels (one per task) for each ablated ``key``,
    one line per value (median success, one-std band), HER as the reference. ``runs``:
    as for :func:`ablation_runs`.

    Raises:
        ValueError: no ablation runs for a key under ``root``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(root) if runs is None else runs
    per_key = {}
    for key in keys:
        selected = ablation_runs(root, key, base=base, references=references, runs=runs)
        if not selected:
            raise ValueError(
                f"no ablation runs for {key!r} under {' '.join(map(str, _as_roots(root)))}: "
                f"expected folders <task>/{base},{key}=<value>/seed<k>"
            )
        per_key[key] = selected
    tasks = sorted({t for selected in per_key.values() for t, _ in selected})
    fig, axes = plt.subplots(len(keys), len(tasks), figsize=(5 * len(tasks), 3.8 * len(keys)), squeeze=False)
    for row, key in zip(axes, keys):
        for ax, task in zip(row, tasks):
            curves = [(m, s) for (t, m), s in per_key[key].items() if t == task]
            _panel(ax, curves, x="env_steps", y="eval/success_rate", max_x=max_x, title=f"{task}: {key}")
    return _save(fig, path)


def log_figures(
    run_dir: str | os.PathLike,
    figures: Mapping[str, str | os.PathLike],
    *,
    wandb_mode: str = "offline",
    project: str = "torchrl-hcg",
    exp_name: str = "figures",
) -> Path:
    """Logs PNG figures to a wandb run kept in ``run_dir`` (offline by default: ``wandb sync
    run_dir/wandb/offline-run-*`` uploads it later) and returns ``run_dir``.

    ``wandb_mode="disabled"`` logs nothing (the PNG files are the record).
    """
    from torchrl_hcg.utils.run_logger import RunLogger

    run_dir = Path(run_dir)
    if wandb_mode == "disabled":
        return run_dir
    missing = [str(p) for p in figures.values() if not Path(p).exists()]
    if missing:
        raise FileNotFoundError(f"figures to log do not exist: {missing}")
    run_logger = RunLogger(run_dir, backends=("wandb",), project=project, exp_name=exp_name, wandb_mode=wandb_mode)
    try:
        for name, path in figures.items():
            run_logger.log_image(name, path, step=0)
    finally:
        run_logger.close()
    return run_dir
