"""Run a grid of {tasks} × {methods} × {seeds} with recipes/ddpg_hcg.py, then plot Figure 2.

    python recipes/run_grid.py --root runs/grid --tasks FetchPush-v4 FetchSlide-v4 \\
        --methods her hcg --seeds 0 1 2 --jobs 2 -- trainer.epochs=20
    python recipes/run_grid.py --root runs/ablation --tasks PointMassGoal-v0 --methods her hcg \
        --vary hcg.lipschitz=0.5,2,20 hcg.num_clusters=16,256 -- trainer.epochs=12

Each run lands in ROOT/<task>/<method>/seed<k> (metrics.csv, metrics.jsonl, config.yaml,
checkpoint/). Run the same command again after an interruption: finished runs are
skipped and interrupted ones resume from their last checkpoint. Everything after ``--``
is passed to every run as hydra overrides. ``--jobs`` defaults to as many runs as fit on
the usable cores without oversubscription (a run keeps its learner's ``threads`` busy in the
synchronous loop, plus its env workers with ``env.collection=overlap``: ``scale=paper``, one
run on 2 cores); a larger ``--jobs`` is warned about.
``--export DEST`` copies the finished runs' small files (no checkpoints) into DEST, a
folder to commit that plot_results.py reads like ROOT (``--unfinished``: runs in progress
too, with PROGRESS.json; ``--note TEXT``: stored in each DONE.json / PROGRESS.json).
``--finish-within MINUTES`` starts only the runs estimated (from the finished runs under
ROOT, and under ``--estimate-from DIR...``, e.g. the exports in docs/runs/) to end within
MINUTES of the grid's start; the others are deferred. ``--vary KEY=V1,V2`` adds
one-at-a-time ablation runs (Figure 3) in ROOT/<task>/<method>,KEY=V/seed<k>. ``--code REF``
runs every run and resume from a clean clone of commit REF (a tag, branch or hash of this
repository) in ROOT/.code/, so a grid that spans sessions keeps one code while the working
tree moves on; each run records the commit in CODE.json and is never resumed with other
code. At the end
the script writes Figure 2 (and Figure 3 with ``--vary``) into ROOT and logs them to an
offline wandb run in ROOT/figures.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from torchrl_hcg.utils.grid import (
    ORDERS,
    applies_to,
    auto_jobs,
    busy_cores,
    estimate_minutes_left,
    export_runs,
    finished_runs,
    grid_status,
    parse_vary,
    plan_grid,
    run_grid,
)
from torchrl_hcg.utils.pinned_code import pin_code
from torchrl_hcg.utils.plotting import load_runs, log_figures, plot_ablation, plot_curves
from torchrl_hcg.utils.priority import valid_nice
from torchrl_hcg.utils.provenance import cpu_info
from torchrl_hcg.utils.signals import exit_on_termination

RECIPE = Path(__file__).resolve().parent / "ddpg_hcg.py"


def _jobs(jobs: int | None, overrides: list[str]) -> int:
    """``--jobs``, or as many runs as fit on the usable cores; warns when the given number
    oversubscribes them (the runs then slow each other down more than they gain)."""
    from hydra import compose, initialize_config_dir

    from torchrl_hcg.trainers.config import register_configs

    register_configs()  # the recipe's schema (ddpg_hcg_schema)
    with initialize_config_dir(config_dir=str(RECIPE.parent / "config"), version_base=None):
        cfg = compose("ddpg_hcg", overrides=list(overrides))
    per_run = busy_cores(int(cfg.threads), int(cfg.env.num_workers), str(cfg.env.collection))
    cores = cpu_info()["usable_cores"]
    fit = auto_jobs(cores, per_run)
    if jobs is None:
        logging.info("--jobs %d: %d usable cores, each run keeps %d busy (threads=%s, env.num_workers=%s, %s)",
                     fit, cores, per_run, cfg.threads, cfg.env.num_workers, cfg.env.collection)
        return fit
    if jobs * per_run > cores:
        logging.warning("--jobs %d x %d busy cores a run (threads=%s, env.num_workers=%s) on %d usable cores: the runs "
                        "will slow each other (two paper-scale runs on 2 cores kept 28 of 60 solo-minutes an hour, "
                        "docs/lab-notes.md 9); --jobs %d fits", jobs, per_run, cfg.threads, cfg.env.num_workers,
                        cores, fit)
    return jobs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default="runs/grid")
    ap.add_argument("--tasks", nargs="+", default=["FetchPush-v4"])
    ap.add_argument("--methods", nargs="+", default=["her", "hcg"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--jobs", type=int, default=None,
                    help="runs at a time (default: as many as fit on the usable cores without oversubscription, "
                         "from the runs' threads and env workers)")
    ap.add_argument("--vary", nargs="*", default=[], metavar="KEY=V1,V2", help="one-at-a-time ablation values")
    ap.add_argument("--combine", nargs="+", default=[], metavar="KEY=VALUE",
                    help="one more variant that sets all these overrides together, e.g. "
                         "hcg.candidate_pool=pool hcg.weighting=flat (folder <method>,<k1>=<v1>,<k2>=<v2>)")
    ap.add_argument("--variants-only", action="store_true",
                    help="run the --vary/--combine variants without the methods' default runs (done elsewhere)")
    ap.add_argument("--order", default=ORDERS[0], choices=ORDERS,
                    help="seeds: every method at seed 0 first, then seed 1, ... (a stopped grid stays comparable)")
    ap.add_argument("--status", action="store_true",
                    help="print each run's state (done/partial/started/todo, steps, success, "
                         "estimated minutes left) and exit")
    ap.add_argument("--export", metavar="DEST", default=None,
                    help="copy the finished runs' metrics, config and DONE.json (no checkpoints) into "
                         "DEST/<task>/<method>/seed<k>, a folder to commit, and exit")
    ap.add_argument("--unfinished", action="store_true",
                    help="with --export: also export runs that have logged an epoch, with PROGRESS.json")
    ap.add_argument("--note", default=None, help="with --export: a note stored in each DONE.json / PROGRESS.json")
    ap.add_argument("--finish-within", type=float, default=None, metavar="MINUTES",
                    help="start a run only if it is estimated to finish within MINUTES of the grid's start (from "
                         "the finished runs under ROOT, as --status estimates); others are deferred, not started. "
                         "For a machine taken back at a known time, where a run cut short loses its work")
    ap.add_argument("--estimate-from", nargs="+", default=[], metavar="DIR",
                    help="more finished runs for --status and --finish-within to estimate by (exported runs, e.g. "
                         "docs/runs/paper23, on a machine whose grid root is new)")
    ap.add_argument("--code", default=None, metavar="REF",
                    help="run every run (and resume) from a clean clone of this commit, tag or branch, made in "
                         "ROOT/.code/ (default: this working tree)")
    ap.add_argument("--nice", type=int, default=None, metavar="N",
                    help="run every run at nice N (0-19), each in a session of its own whose scheduler autogroup "
                         "is lowered too: `nice -n 19` alone still gets an equal share against other sessions "
                         "where the kernel has autogroups (torchrl_hcg/utils/priority.py)")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--wandb", default="offline", choices=["offline", "online", "disabled"],
                    help="where the grid's figures are logged (each run logs its own metrics)")
    ap.add_argument("overrides", nargs="*", help="hydra overrides for every run (after --)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    try:
        vary = parse_vary(args.vary)
    except ValueError as err:
        ap.error(str(err))
    try:
        runs = plan_grid(args.root, args.tasks, args.methods, args.seeds, vary=vary, order=args.order,
                         variants_only=args.variants_only, combine=args.combine)
    except ValueError as err:
        ap.error(str(err).replace("variants_only", "--variants-only"))
    if args.jobs is not None and args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.nice is not None and not valid_nice(args.nice):
        ap.error(f"--nice {args.nice}: use an integer from 0 (normal priority) to 19 (idle CPU only)")
    for folder in args.estimate_from:
        if not Path(folder).is_dir():
            ap.error(f"--estimate-from {folder!r}: not a folder (a grid root or an export such as docs/runs/paper23)")

    def references():  # the finished runs the estimates go by: ROOT's, then the --estimate-from folders'
        return [r for folder in (args.root, *args.estimate_from) for r in finished_runs(folder)]

    if args.status:
        print("\n".join(grid_status(runs, jobs=_jobs(args.jobs, args.overrides), references=references())))
        return 0
    if args.export:
        written = export_runs(runs, args.export, unfinished=args.unfinished, note=args.note)
        which = "finished or started" if args.unfinished else "the finished ones"
        logging.info("exported %d of %d runs (%s) to %s", len(written), len(runs), which, args.export)
        return 0
    if args.finish_within is not None and args.finish_within <= 0:
        ap.error(f"--finish-within must be > 0 minutes, got {args.finish_within:g}")
    code = None
    if args.code is not None:
        try:
            code = pin_code(args.code, args.root)
        except (ValueError, RuntimeError) as err:
            ap.error(str(err))
        logging.info("grid code: commit %s (--code %s), from %s", code.commit, args.code, code.path)
    args.jobs = _jobs(args.jobs, args.overrides)
    deadline = None if args.finish_within is None else time.time() + 60 * args.finish_within

    def estimate(run):
        return estimate_minutes_left([run], references())[0][0]

    logging.info("grid: %d runs (%d tasks x %d method variants x %d seeds)", len(runs), len(args.tasks),
                 len(runs) // max(1, len(args.tasks) * len(args.seeds)), len(args.seeds))
    with exit_on_termination():  # kill/SIGTERM stops the running runs too (each keeps its last checkpoint)
        result = run_grid(runs, code.recipe if code is not None else RECIPE, overrides=args.overrides, jobs=args.jobs,
                          code=code,
                          grid_command=["python", "recipes/run_grid.py", *(sys.argv[1:] if argv is None else argv)],
                          deadline=deadline, estimate=estimate if deadline is not None else None, nice=args.nice)
    logging.info("grid: %d done, %d skipped (already finished), %d failed, %d deferred (would not finish within "
                 "--finish-within)", len(result["ok"]), len(result["skipped"]), len(result["failed"]),
                 len(result["deferred"]))
    if not args.no_plot:
        all_runs = load_runs(args.root)
        curves = {k: v for k, v in all_runs.items() if "," not in k[1]}
        if curves:
            figures = {"figure2_success": plot_curves(curves, Path(args.root) / "figure2_success.png")}
            if vary and "hcg" in args.methods:
                keys = [k for k in vary if applies_to(k, "hcg")]
                figures["figure3_ablation"] = plot_ablation(args.root, keys, Path(args.root) / "figure3_ablation.png",
                                                            runs=all_runs)
            for out in figures.values():
                logging.info("figure: %s", out)
            if args.wandb != "disabled":
                log_figures(Path(args.root) / "figures", figures, wandb_mode=args.wandb)
                logging.info("figures logged to wandb (%s) in %s", args.wandb, Path(args.root) / "figures")
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
