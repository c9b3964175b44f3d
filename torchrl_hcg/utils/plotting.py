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
