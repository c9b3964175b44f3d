"""Figure 2 (median success rate vs env steps, one-std band) and Figure 3 (ablations) from
a folder of runs, plus the table of success at fixed budgets.

    python recipes/plot_results.py runs/results docs/fig2_success.png [--max-steps 100000]
    python recipes/plot_results.py runs/ablation docs/fig2_pointmass.png \\
        --ablation hcg.lipschitz hcg.num_clusters --ablation-out docs/fig3_ablation.png
    python recipes/plot_results.py runs/results_w2 docs/fig2_fetchpush_methods.png \\
        --metrics hcg/entropy_p_he hcg/entropy_p_skewed --metrics-out docs/hcg_curriculum.png
    python recipes/plot_results.py docs/runs/preset_fast docs/runs/preset_fast_partial fig.png  # two roots, pooled

Runs are read from ``ROOT/<task>/<method>/<seed>/metrics.jsonl`` under each ROOT given (the
layout the recipe writes with ``logger.run_dir=ROOT/<task>/<method>/seed<k>``; ablation variants are the
``<method>,<key>=<value>`` folders ``recipes/run_grid.py --vary`` writes). The figures are
also logged to an offline wandb run in the first ROOT's ``figures`` (``--wandb disabled`` to skip).
Prints the table of median success at each step budget and the area under the median curve
to each budget (``torchrl_hcg.utils.tables.budget_table``); ``--intervals BUDGET`` adds the
IQM over seeds with 95 % stratified-bootstrap intervals and P(method > --reference)
(``torchrl_hcg.utils.tables.interval_table_rows``), and ``--reach 0.5`` the env steps to
reach that success with P(sooner than --reference) (``reach_table_rows``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_hcg.utils.plotting import load_runs, log_figures, plot_ablation, plot_curves, plot_metrics
from torchrl_hcg.utils.tables import budget_table, interval_table_rows, reach_table_rows, window_table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", nargs="+",
                    help="run folder(s); the runs of several are pooled (e.g. finished and partial exports)")
    ap.add_argument("out", help="Figure 2 PNG")
    ap.add_argument("--max-steps", type=float, default=None)
    ap.add_argument("--budgets", type=float, nargs="*", default=[25_000, 50_000, 100_000, 200_000])
    ap.add_argument("--window", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="also print each seed's mean success over evaluations in (LO, HI]")
    ap.add_argument("--seeds", type=int, nargs="*", default=None,
                    help="only the seed<k> folders of these seeds (e.g. those every method finished)")
    ap.add_argument("--tasks", nargs="*", default=None, help="only these tasks")
    ap.add_argument("--methods", nargs="*", default=None, help="Figure 2 methods (default: all but ablation variants)")
    ap.add_argument("--ablation", nargs="*", default=[], help="keys of Figure 3, e.g. hcg.lipschitz hcg.num_clusters")
    ap.add_argument("--ablation-out", default=None, help="Figure 3 PNG (default: OUT with _ablation)")
    ap.add_argument("--metrics", nargs="*", default=[],
                    help="also plot these logged metrics per method, e.g. hcg/entropy_p_he train/td_error")
    ap.add_argument("--metrics-out", default=None, help="metrics PNG (default: OUT with _metrics)")
    ap.add_argument("--intervals", type=float, default=None, metavar="BUDGET",
                    help="also print IQM and 95%% stratified-bootstrap intervals over seeds at this budget "
                         "(success, AUC, --window mean) and P(AUC > --reference)")
    ap.add_argument("--reference", default="her", help="the method P(AUC > reference) compares with")
    ap.add_argument("--reach", type=float, default=None, metavar="SUCCESS",
                    help="with --intervals: also print the env steps each method's seeds took to reach this "
                         "success (IQM [95%% CI]) and P(sooner than --reference)")
    ap.add_argument("--wandb", default="offline", choices=["offline", "online", "disabled"])
    args = ap.parse_args(argv)
    try:
        loaded = load_runs(args.root, seeds=args.seeds)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    all_runs = {k: v for k, v in loaded.items() if args.tasks is None or k[0] in args.tasks}
    runs = {k: v for k, v in all_runs.items() if (k[1] in args.methods if args.methods else "," not in k[1])}
    if not runs:
        raise SystemExit(f"no runs found under {' '.join(args.root)} (expected <task>/<method>/<seed>/metrics.jsonl)")
    figures = {"figure2_success": plot_curves(runs, args.out, max_x=args.max_steps)}
    print(f"wrote {args.out}")
    print("\n".join(budget_table(runs, args.budgets, max_steps=args.max_steps)))
    if args.window:
        try:
            print("\n".join(window_table(runs, *args.window)))
        except ValueError as err:
            raise SystemExit(str(err)) from None
    if args.intervals:
        print("\n".join(interval_table_rows(runs, args.intervals, window=tuple(args.window) if args.window else None,
                                           reference=args.reference)))
        if args.reach is not None:
            print("\n".join(reach_table_rows(runs, args.reach, args.intervals, reference=args.reference)))
    elif args.reach is not None:
        raise SystemExit("--reach needs --intervals BUDGET (the budget by which a seed counts as not reaching it)")
    if args.ablation:
        out = Path(args.ablation_out or Path(args.out).with_name(Path(args.out).stem + "_ablation.png"))
        try:
            figures["figure3_ablation"] = plot_ablation(args.root, args.ablation, out, max_x=args.max_steps,
                                                        runs=all_runs)
        except ValueError as err:
            raise SystemExit(str(err)) from None
        print(f"wrote {out}")
        for key in args.ablation:
            variants = {k: v for k, v in all_runs.items() if k[1].startswith(f"hcg,{key}=")}
            print("\n".join(budget_table(variants, args.budgets, max_steps=args.max_steps)[2:]))
    if args.metrics:
        out = Path(args.metrics_out or Path(args.out).with_name(Path(args.out).stem + "_metrics.png"))
        try:
            figures["metrics"] = plot_metrics(runs, args.metrics, out, max_x=args.max_steps)
        except ValueError as err:
            raise SystemExit(str(err)) from None
        print(f"wrote {out}")
    if args.wandb != "disabled":
        d = log_figures(Path(args.root[0]) / "figures", figures, wandb_mode=args.wandb)
        print(f"figures logged to wandb ({args.wandb}) in {d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
