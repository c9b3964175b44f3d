"""Run a grid of {tasks} × {methods} × {seeds} with recipes/ddpg_hcg.py, then plot Figure 2.

    python recipes/run_grid.py --root runs/grid --tasks FetchPush-v4 FetchSlide-v4 \\
        --methods her hcg --seeds 0 1 2 --jobs 2 -- trainer.epochs=20

Each run lands in ROOT/<task>/<method>/seed<k> (metrics.csv, metrics.jsonl, config.yaml,
checkpoint/). Run the same command again after an interruption: finished runs are
skipped and interrupted ones resume from their last checkpoint. Everything after ``--``
is passed to every run as hydra overrides. ``--jobs`` defaults to the number of cores.
"""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from torchrl_hcg.utils.grid import plan_grid, run_grid
from torchrl_hcg.utils.plotting import load_runs, plot_curves

RECIPE = Path(__file__).resolve().parent / "ddpg_hcg.py"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default="runs/grid")
    ap.add_argument("--tasks", nargs="+", default=["FetchPush-v4"])
    ap.add_argument("--methods", nargs="+", default=["her", "hcg"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("overrides", nargs="*", help="hydra overrides for every run (after --)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    runs = plan_grid(args.root, args.tasks, args.methods, args.seeds)
    result = run_grid(runs, RECIPE, overrides=args.overrides, jobs=args.jobs)
    logging.info("grid: %d done, %d skipped (already finished), %d failed",
                 len(result["ok"]), len(result["skipped"]), len(result["failed"]))
    if not args.no_plot:
        curves = load_runs(args.root)
        if curves:
            out = plot_curves(curves, Path(args.root) / "figure2_success.png")
            logging.info("figure: %s", out)
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
