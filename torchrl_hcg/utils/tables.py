"""The methods × tasks table: success at fixed env-step budgets and the area under the curve."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from torchrl_hcg.utils.plotting import curve_stats

__all__ = ["budget_table", "interval_table_rows", "reach_table_rows", "seed_scores", "steps_to_reach", "wall_to_reach",
           "window_table"]


def _reached(rows: Sequence[dict], budget: float, x: str, y: str) -> bool:
    return any(r.get(y) is not None and r[x] >= budget for r in rows)


def budget_table(
    runs: Mapping[tuple[str, str], Sequence[Sequence[dict]]],
    budgets: Sequence[float],
    *,
    max_steps: float | None = None,
    x: str = "env_steps",
    y: str = "eval/success_rate",
) -> list[str]:
    """Markdown table rows: per ``(task, method)``, the median ± std success over seeds at
    each budget, the area under the median curve up to each budget, the AUC over all
    steps every seed reached, and each seed's wall-clock minutes and env steps at its last
    row (``wall_time``, when logged).

    Runs of one grid can be cut short at different points, so each budget is computed
    from the seeds that reached it; a cell from fewer seeds than the row has says how
    many (``(2/3)``), and a budget no seed reached is ``–``. The AUC to a budget ``b`` is
    the mean of the median curve over the evaluations at steps ``≤ b`` that those seeds
    share, i.e. the area under the curve divided by its length, in success units.

    Args:
        runs: ``{(task, method): [rows of seed 0, rows of seed 1, ...]}``, each row a
            metrics dict (what :func:`~torchrl_hcg.utils.plotting.load_runs` returns).
        budgets: env-step budgets (values of ``x``) to report.
        max_steps: ignore evaluations after this many steps.

    Examples:
        >>> rows = lambda *v: [{"env_steps": 1000 * (i + 1), "eval/success_rate": s} for i, s in enumerate(v)]
        >>> runs = {("T", "her"): [rows(0.0, 0.4, 0.8), rows(0.2, 0.6)]}
        >>> for line in budget_table(runs, [2000, 3000]): print(line)
        | task | method | seeds | 2k | 3k | AUC to 2k | AUC to 3k | AUC (to last common step) | wall min (steps) per seed |
        |---|---|---|---|---|---|---|---|---|
        | T | her | 2 | 0.50 ± 0.10 | 0.80 ± 0.00 (1/2) | 0.300 | 0.400 (1/2) | 0.300 (to 2000) | – |
    """  # noqa: E501 (a doctest output row)
    head = [f"{b / 1000:g}k" for b in budgets]
    lines = ["| task | method | seeds | " + " | ".join(head + [f"AUC to {h}" for h in head])
             + (" | " if head else "") + "AUC (to last common step) | wall min (steps) per seed |",
             "|---|---|---|" + "---|" * (2 * len(budgets) + 2)]
    for (task, method), seeds in sorted(runs.items()):
        n = len(seeds)
        success, auc = [], []
        for b in budgets:
            if max_steps is not None and b > max_steps:
                success.append("–")
                auc.append("–")
                continue
            reached = [rows for rows in seeds if _reached(rows, b, x, y)]
            note = "" if len(reached) == n else f" ({len(reached)}/{n})"
            xs, med, std, _ = curve_stats(reached, x=x, y=y, max_x=b)
            hit = np.nonzero(xs == b)[0]
            success.append(f"{med[hit[0]]:.2f} ± {std[hit[0]]:.2f}{note}" if len(hit) else "–")
            auc.append(f"{float(np.mean(med)):.3f}{note}" if len(hit) else "–")
        xs, med, _, _ = curve_stats(seeds, x=x, y=y, max_x=max_steps)
        last = f"{float(np.mean(med)):.3f} (to {int(xs[-1])})" if len(xs) else "–"
        walls = [(rows[-1]["wall_time"] / 60, rows[-1].get(x, 0)) for rows in seeds if rows and "wall_time" in rows[-1]]
        wall = ", ".join(f"{m:.1f} ({s / 1000:g}k)" for m, s in walls) or "–"
        lines.append(f"| {task} | {method} | {n} | " + " | ".join(success + auc + [last, wall]) + " |")
    return lines


def window_table(
    runs: Mapping[tuple[str, str], Sequence[Sequence[dict]]],
    lo: float,
    hi: float,
    *,
    x: str = "env_steps",
    y: str = "eval/success_rate",
) -> list[str]:
    """Markdown table rows: per ``(task, method)``, each seed's mean of ``y`` over the
    evaluations with ``lo < x <= hi`` (a late window smooths 10-episode evaluations), and
    the mean ± std of those over seeds. A seed is counted only if it reached ``hi``; the
    others are listed as ``–`` and the seeds column says how many were used (``2/3``).

    Raises:
        ValueError: if ``hi <= lo``.

    Examples:
        >>> rows = lambda *v: [{"env_steps": 1000 * (i + 1), "eval/success_rate": s} for i, s in enumerate(v)]
        >>> runs = {("T", "her"): [rows(0.0, 0.4, 0.8), rows(0.2, 0.6, 0.2), rows(0.0)]}
        >>> for line in window_table(runs, 1000, 3000): print(line)
        | task | method | seeds | mean over (1k, 3k] per seed | mean ± std over seeds |
        |---|---|---|---|---|
        | T | her | 2/3 | 0.60, 0.40, – | 0.50 ± 0.10 |
    """
    if hi <= lo:
        raise ValueError(f"the window (lo, hi] must have hi > lo, got lo={lo}, hi={hi}.")
    lines = [f"| task | method | seeds | mean over ({lo / 1000:g}k, {hi / 1000:g}k] per seed | mean ± std over seeds |",
             "|---|---|---|---|---|"]
    for (task, method), seeds in sorted(runs.items()):
        means = []
        for rows in seeds:
            vals = [r[y] for r in rows if r.get(y) is not None and lo < r[x] <= hi]
            means.append(float(np.mean(vals)) if vals and _reached(rows, hi, x, y) else None)
        used = [m for m in means if m is not None]
        per_seed = ", ".join("–" if m is None else f"{m:.2f}" for m in means)
        summary = f"{np.mean(used):.2f} ± {np.std(used):.2f}" if used else "–"
        lines.append(f"| {task} | {method} | {len(used)}/{len(seeds)} | {per_seed} | {summary} |")
    return lines


def seed_scores(
    seeds: Sequence[Sequence[dict]],
    *,
    budget: float,
    window: tuple[float, float] | None = None,
    x: str = "env_steps",
    y: str = "eval/success_rate",
) -> dict[str, np.ndarray]:
    """Per-seed scores of one ``(task, method)`` for interval estimates, over the seeds that
    reached ``budget``: ``success`` at the budget's evaluation, ``auc`` (the mean of the
    seed's curve over evaluations ``<= budget``, the area divided by its length), and with
    ``window=(lo, hi)`` the seed's mean over ``lo < x <= hi``.

    Examples:
        >>> rows = lambda *v: [{"env_steps": 1000 * (i + 1), "eval/success_rate": s} for i, s in enumerate(v)]
        >>> seeds = [rows(0.0, 0.4, 0.8), rows(0.2, 0.6), rows(0.2, 0.2, 0.2)]
        >>> out = seed_scores(seeds, budget=3000, window=(1000, 3000))
        >>> {k: v.round(2).tolist() for k, v in out.items()}
        {'success': [0.8, 0.2], 'auc': [0.4, 0.2], 'window': [0.6, 0.2]}
    """
    success, auc, win = [], [], []
    for rows in seeds:
        pts = [(r[x], r[y]) for r in rows if r.get(y) is not None and r[x] <= budget]
        if not pts or not _reached(rows, budget, x, y):
            continue
        at = [v for s, v in pts if s == budget]
        success.append(at[0] if at else pts[-1][1])
        auc.append(float(np.mean([v for _, v in pts])))
        if window is not None:
            lo, hi = window
            win.append(float(np.mean([v for s, v in pts if lo < s <= hi] or [np.nan])))
    out = {"success": np.array(success), "auc": np.array(auc)}
    if window is not None:
        out["window"] = np.array(win)
    return out


def interval_table_rows(
    runs: Mapping[tuple[str, str], Sequence[Sequence[dict]]],
    budget: float,
    *,
    window: tuple[float, float] | None = None,
    reference: str | None = "her",
    reps: int = 2000,
    x: str = "env_steps",
    y: str = "eval/success_rate",
) -> list[str]:
    """Markdown rows: per ``(task, method)``, the IQM over seeds with a 95 % stratified
    bootstrap interval of the success at ``budget``, of the AUC to ``budget`` and (with
    ``window``) of the window mean, and ``P(method > reference)`` on the AUC with its
    interval (:mod:`torchrl_hcg.utils.stats`). Seeds that did not reach ``budget`` are left
    out; the seeds column counts those used.

    Examples:
        >>> rows = lambda *v: [{"env_steps": 1000 * (i + 1), "eval/success_rate": s} for i, s in enumerate(v)]
        >>> runs = {("T", "her"): [rows(0.0, 0.2), rows(0.0, 0.4)], ("T", "hcg"): [rows(0.4, 0.8), rows(0.6, 1.0)]}
        >>> for line in interval_table_rows(runs, 2000, reps=100): print(line)
        | task | method | seeds | success at 2k, IQM [95% CI] | AUC to 2k, IQM [95% CI] | P(AUC > her) [95% CI] |
        |---|---|---|---|---|---|
        | T | hcg | 2 | 0.90 [0.80, 1.00] | 0.70 [0.60, 0.80] | 1.00 [1.00, 1.00] |
        | T | her | 2 | 0.30 [0.20, 0.40] | 0.15 [0.10, 0.20] | – |
    """  # noqa: E501 (a doctest output row)
    from torchrl_hcg.utils.stats import iqm, probability_of_improvement_ci, stratified_bootstrap_ci

    b = f"{budget / 1000:g}k"
    cols = [f"success at {b}, IQM [95% CI]", f"AUC to {b}, IQM [95% CI]"]
    if window is not None:
        cols.append(f"mean over ({window[0] / 1000:g}k, {window[1] / 1000:g}k], IQM [95% CI]")
    cols.append(f"P(AUC > {reference}) [95% CI]" if reference else "")
    cols = [c for c in cols if c]
    lines = ["| task | method | seeds | " + " | ".join(cols) + " |", "|---|---|---|" + "---|" * len(cols)]
    scores = {k: seed_scores(v, budget=budget, window=window, x=x, y=y) for k, v in runs.items()}

    def cell(a: np.ndarray) -> str:
        if a.size == 0:
            return "–"
        point, lo, hi = stratified_bootstrap_ci(a, iqm, reps=reps)
        return f"{point:.2f} [{lo:.2f}, {hi:.2f}]"

    for (task, method), sc in sorted(scores.items()):
        cells = [cell(sc["success"]), cell(sc["auc"])]
        if window is not None:
            cells.append(cell(sc["window"]))
        if reference:
            ref = scores.get((task, reference))
            if method == reference or ref is None or ref["auc"].size == 0 or sc["auc"].size == 0:
                cells.append("–")
            else:
                p, lo, hi = probability_of_improvement_ci(sc["auc"], ref["auc"], reps=reps)
                cells.append(f"{p:.2f} [{lo:.2f}, {hi:.2f}]")
        lines.append(f"| {task} | {method} | {sc['auc'].size} | " + " | ".join(cells) + " |")
    return lines


def steps_to_reach(
    rows: Sequence[dict],
    threshold: float,
    *,
    budget: float,
    x: str = "env_steps",
    y: str = "eval/success_rate",
) -> float | None:
    """The env steps at which a run's success first reaches ``threshold``, interpolated
    linearly between the last evaluation below it and the first at or above it (from
    ``(0, 0)`` before the first evaluation); ``inf`` if no evaluation up to ``budget``
    reaches it and the run got to ``budget`` (censored at the budget); ``None`` if it did
    neither (the run stopped earlier: unknown).

    Examples:
        >>> rows = lambda *v: [{"env_steps": 100 * (i + 1), "eval/success_rate": s} for i, s in enumerate(v)]
        >>> steps_to_reach(rows(0.1, 0.3, 0.7), 0.5, budget=300)  # between 200 (0.3) and 300 (0.7)
        250.0
        >>> steps_to_reach(rows(0.1, 0.3), 0.5, budget=200), steps_to_reach(rows(0.1), 0.5, budget=200)
        (inf, None)
    """
    prev_x, prev_y = 0.0, 0.0
    for r in sorted((r for r in rows if r.get(y) is not None and r[x] <= budget), key=lambda r: r[x]):
        cx, cy = float(r[x]), float(r[y])
        if cy >= threshold:  # > prev_y, which was below it
            return prev_x + (threshold - prev_y) / (cy - prev_y) * (cx - prev_x)
        prev_x, prev_y = cx, cy
    return float("inf") if _reached(rows, budget, x, y) else None


def wall_to_reach(rows: Sequence[dict], threshold: float, *, budget: float, x: str = "env_steps",
                  y: str = "eval/success_rate") -> float | None:
    """The ``wall_time`` (seconds) at which a run's success first reaches ``threshold``
    within ``budget`` (of ``x``), interpolated linearly as :func:`steps_to_reach` does;
    ``None`` if it does not reach it by then or logs no ``wall_time``.

    Examples:
        >>> rows = [{"env_steps": 100 * (i + 1), "wall_time": 60.0 * (i + 1), "eval/success_rate": s}
        ...         for i, s in enumerate((0.1, 0.3, 0.7))]
        >>> wall_to_reach(rows, 0.5, budget=300), wall_to_reach(rows, 0.5, budget=200)
        (150.0, None)
    """
    timed = [r for r in rows if r.get(x) is not None and r[x] <= budget and r.get("wall_time") is not None]
    # no wall-time budget: steps_to_reach's None is "not reached among these rows"
    return steps_to_reach(timed, threshold, budget=float("inf"), x="wall_time", y=y)


def reach_table_rows(
    runs: Mapping[tuple[str, str], Sequence[Sequence[dict]]],
    threshold: float,
    budget: float,
    *,
    reference: str | None = "her",
    reps: int = 2000,
    x: str = "env_steps",
    y: str = "eval/success_rate",
) -> list[str]:
    """Markdown rows: per ``(task, method)``, the env steps each seed took to reach success
    ``threshold`` (:func:`steps_to_reach`), their IQM with a 95 % stratified-bootstrap
    interval when every seed reached it within ``budget`` (else the median, ``> budget``
    when most did not), and ``P(sooner than reference)``: the probability that a seed of
    the method reaches ``threshold`` in fewer steps than a seed of ``reference`` (seeds
    that never reach it tie at the budget; Mann-Whitney, bootstrap interval). Seeds that
    stopped before ``budget`` without reaching it are left out. When the rows log
    ``wall_time`` (the trainer's own seconds, without the time a run was stopped), a last
    column gives each seed's wall-clock minutes to ``threshold``, interpolated like the steps
    (``–`` for a seed that did not reach it within ``budget``).

    Examples:
        >>> rows = lambda *v: [{"env_steps": 100 * (i + 1), "eval/success_rate": s} for i, s in enumerate(v)]
        >>> runs = {("T", "her"): [rows(0.0, 0.2, 0.6), rows(0.0, 0.1, 0.3)],
        ...         ("T", "hcg"): [rows(0.0, 1.0, 1.0), rows(0.5, 0.9, 1.0)]}
        >>> for line in reach_table_rows(runs, 0.5, 300, reps=100): print(line)
        | task | method | seeds reaching 0.5 by 0.3k | env steps to 0.5 | P(sooner than her) [95% CI] |
        |---|---|---|---|---|
        | T | hcg | 2/2 | 125 [100, 150] (IQM [95% CI]) | 1.00 [1.00, 1.00] |
        | T | her | 1/2 | > 0.3k (median) | – |
    """  # noqa: E501 (a doctest output row)
    from torchrl_hcg.utils.stats import iqm, probability_of_improvement_ci, stratified_bootstrap_ci

    b = f"{budget / 1000:g}k"
    timed = any("wall_time" in r for seeds in runs.values() for rows in seeds for r in rows)
    lines = [f"| task | method | seeds reaching {threshold:g} by {b} | env steps to {threshold:g} | "
             + (f"P(sooner than {reference}) [95% CI] |" if reference else "")
             + (f" wall min to {threshold:g} per seed |" if timed else ""),
             "|---|---|---|---|" + ("---|" if reference else "") + ("---|" if timed else "")]
    steps = {k: np.array([v for v in (steps_to_reach(r, threshold, budget=budget, x=x, y=y) for r in seeds)
                          if v is not None]) for k, seeds in runs.items()}

    def fmt(v: float) -> str:
        return f"> {b}" if np.isinf(v) else f"{v:.0f}" if v < 10_000 else f"{v / 1000:.0f}k"

    for (task, method), st in sorted(steps.items()):
        reached = int(np.isfinite(st).sum())
        if st.size == 0:
            cell = "–"
        elif reached == st.size:
            point, lo, hi = stratified_bootstrap_ci(st, iqm, reps=reps)
            cell = f"{fmt(point)} [{fmt(lo)}, {fmt(hi)}] (IQM [95% CI])"
        else:
            cell = f"{fmt(float(np.median(st)))} (median)"
        line = f"| {task} | {method} | {reached}/{st.size} | {cell} |"
        if reference:
            ref = steps.get((task, reference))
            if method == reference or ref is None or ref.size == 0 or st.size == 0:
                line += " – |"
            else:
                # sooner = fewer steps: P(-X > -Y); never reached (inf) ties with never reached
                p, lo, hi = probability_of_improvement_ci(-st, -ref, reps=reps)
                line += f" {p:.2f} [{lo:.2f}, {hi:.2f}] |"
        if timed:
            minutes = [wall_to_reach(rows, threshold, budget=budget, x=x, y=y) for rows in runs[(task, method)]]
            line += " " + ", ".join("–" if m is None else f"{m / 60:.0f}" for m in minutes) + " |"
        lines.append(line)
    return lines
