"""Figure 2 (median success rate vs env steps, one-std band) from a folder of runs.

    python recipes/plot_results.py runs/results docs/fig2_success.png [--max-steps 100000]

Runs are read from ``ROOT/<task>/<method>/<seed>/metrics.jsonl`` (the layout the recipe
writes with ``logger.run_dir=ROOT/<task>/<method>/seed<k>``). Prints the table of median
success at each step budget and the area under the median curve.
"""
from __future__ import annotations

import argparse

import numpy as np

from torchrl_hcg.utils.plotting import curve_stats, load_runs, plot_curves


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("out")
    ap.add_argument("--max-steps", type=float, default=None)
    ap.add_argument("--budgets", type=float, nargs="*", default=[25_000, 50_000, 100_000, 200_000])
    ap.add_argument("--tasks", nargs="*", default=None, help="only these tasks")
    args = ap.parse_args()
    runs = {k: v for k, v in load_runs(args.root).items() if args.tasks is None or k[0] in args.tasks}
    if not runs:
        raise SystemExit(f"no runs found under {args.root} (expected <task>/<method>/<seed>/metrics.jsonl)")
    plot_curves(runs, args.out, max_x=args.max_steps)
    print(f"wrote {args.out}")
    print("| task | method | seeds | " + " | ".join(f"{int(b/1000)}k" for b in args.budgets) + " | AUC (mean success) |")
    print("|---|---|---|" + "---|" * len(args.budgets) + "---|")
    for (task, method), seeds in sorted(runs.items()):
        xs, med, std, table = curve_stats(seeds, max_x=args.max_steps)
        cells = []
        for b in args.budgets:
            hit = np.nonzero(xs == b)[0]
            cells.append(f"{med[hit[0]]:.2f} ± {std[hit[0]]:.2f}" if len(hit) else "–")
        auc = float(np.mean(med)) if len(med) else float("nan")
        print(f"| {task} | {method} | {len(seeds)} | " + " | ".join(cells) + f" | {auc:.3f} (to {int(xs[-1]) if len(xs) else 0} steps) |")


if __name__ == "__main__":
    main()
