"""Success-rate plots of a run (matplotlib, no display needed)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence


def plot_success(rows: Sequence[dict], path: str | os.PathLike, *, x: str = "env_steps", y: str = "eval/success_rate", title: str = "") -> Path:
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


def load_runs(root: str | os.PathLike) -> dict[tuple[str, str], list[list[dict]]]:
    """Reads ``root/<task>/<method>/<seed>/metrics.jsonl`` into ``{(task, method): [rows per seed]}``."""
    import json

    runs: dict[tuple[str, str], list[list[dict]]] = {}
    for path in sorted(Path(root).glob("*/*/*/metrics.jsonl")):
        task, method = path.parts[-4], path.parts[-3]
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if rows:
            runs.setdefault((task, method), []).append(rows)
    return runs


def curve_stats(seeds: Sequence[Sequence[dict]], *, x: str = "env_steps", y: str = "eval/success_rate", max_x: float | None = None):
    """Median and standard deviation over seeds at the x values all seeds reached."""
    import numpy as np

    common = None
    for rows in seeds:
        xs = {r[x] for r in rows if r.get(y) is not None and (max_x is None or r[x] <= max_x)}
        common = xs if common is None else common & xs
    xs = np.array(sorted(common or []))
    table = np.array([[next(r[y] for r in rows if r[x] == v) for v in xs] for rows in seeds]) if len(xs) else np.zeros((len(seeds), 0))
    return xs, np.median(table, 0) if len(xs) else xs, table.std(0) if len(xs) else xs, table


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
    one panel per task, one line per method (over the seeds each method has).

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
        for (t, method), seeds in sorted(runs.items()):
            if t != task:
                continue
            xs, med, std, _ = curve_stats(seeds, x=x, y=y, max_x=max_x)
            if not len(xs):
                continue
            line, = ax.plot(xs, med, label=f"{method} ({len(seeds)} seeds)")
            ax.fill_between(xs, med - std, med + std, color=line.get_color(), alpha=0.2)
        ax.set_title(task + title_suffix)
        ax.set_xlabel(x.replace("_", " "))
        ax.set_ylabel("median success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
