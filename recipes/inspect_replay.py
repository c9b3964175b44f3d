"""What the training batches of trained runs hold, for any replay kind
(``torchrl_hcg.trainers.inspect.batch_composition``).

    python recipes/inspect_replay.py runs/results_w2/FetchSlide-v4/{her,cher}/seed0
    python recipes/inspect_replay.py runs/results_w2/FetchSlide-v4/cher/seed0 --learning-steps 0 20000 60000
    python recipes/inspect_replay.py RUN --set cher.num_neighbours=1 cher.symmetric=false   # another sampler config

Each run is restored from its last checkpoint (``load_run``: one collector worker, nothing
written to the run folder) and reports, over replay batches drawn as in training: the share
of relabelled transitions, of those whose goal is met after the step (reward 0) and already
before it, of those that move the achieved goal, and the mean distance of the goal to the
pre-step achieved goal. A second line gives the same numbers for batches drawn by plain HER
(``future``, the run's ``replay_k``) from the same buffer: what the run's sampler changes.

``--learning-steps`` sets the sampler's ``learning_step`` before each measurement (CHER's
``λ = (1 + lambda_growth)^learning_step``), so the same buffer is read under the λ of any
point of training; other samplers ignore it. ``--set KEY=VALUE ...`` rebuilds the run with
config overrides on top of its saved config (e.g. another CHER selection) before the
checkpoint is restored.
"""
from __future__ import annotations

import argparse
import json

import torch

from torchrl_hcg.trainers.inspect import batch_composition
from torchrl_hcg.trainers.run import load_run
from torchrl_hcg.utils.run_logger import console_logs_to_stderr


def _line(stats: dict) -> str:
    return (f"relabelled {stats['relabelled']:.3f}, reward 0 {stats['reward_zero']:.3f}, "
            f"goal met before the step {stats['met_before']:.3f}, achieved goal moves "
            f"{stats['moving']:.3f}, |g - ag| {stats['goal_distance']:.4f} ({int(stats['transitions'])} transitions)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run folders (or their checkpoint/)")
    ap.add_argument("--batches", type=int, default=20, help="replay batches per measurement")
    ap.add_argument("--learning-steps", type=int, nargs="*", default=None,
                    help="sampler learning_step values to measure at (CHER's lambda); default: as restored")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides applied on top of each run's saved config")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object per measurement")
    args = ap.parse_args(argv)
    if args.json:
        console_logs_to_stderr()  # stdout: JSON lines only
    torch.set_num_threads(1)
    for run in args.runs:
        try:
            trainer = load_run(run, ["env.num_workers=1", *args.set], rebuild_index=False)
        except FileNotFoundError as err:
            raise SystemExit(str(err)) from None
        sampler = trainer.replay_buffer.sampler
        try:
            if not args.json:
                print(f"{run} ({type(sampler).__name__}, {trainer.counters.env_steps:,} env steps, "
                      f"{trainer.counters.grad_steps:,} gradient steps)")
            restored = getattr(sampler, "learning_step", None)
            steps = args.learning_steps if args.learning_steps and restored is not None else [restored]
            for step in steps:
                torch.manual_seed(args.seed)
                if step is not None:
                    sampler.learning_step = step
                lam = getattr(sampler, "current_lambda", None)
                stats = batch_composition(trainer, args.batches)
                if args.json:
                    print(json.dumps({"run": str(run), "sampler": "run", "repr": repr(sampler),
                                      "learning_step": step, "lambda": lam, **stats}))
                    continue
                where = f"  learning_step {step:,} (lambda {lam:.3g}): " if step is not None else "  this sampler: "
                print(where + _line(stats))
            ref = batch_composition(trainer, args.batches, reference=True,
                                    generator=torch.Generator().manual_seed(args.seed))
            if args.json:
                print(json.dumps({"run": str(run), "sampler": "her_reference", **ref}))
            else:
                print("  HER future on the same buffer: " + _line(ref))
        finally:
            trainer.collector.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
