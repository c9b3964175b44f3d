"""The zero-action control on the evaluation episodes of runs, as one more "method" folder.

    python recipes/zero_action.py runs/results FetchPush-v4 --seeds 0 1 2 --epochs 40

writes ROOT/<task>/zero_action/seed<k>/metrics.jsonl (success per epoch of a policy that
always outputs 0, on the evaluation env a run with that seed uses: seed + 10,000, 10
episodes an epoch), so ``recipes/plot_results.py ROOT ...`` draws it next to the methods.
``--steps-per-epoch`` must match the runs' (default: 50 cycles × 2 episodes × T).
"""
from __future__ import annotations

import argparse
import logging

from torchrl_hcg.envs import horizon
from torchrl_hcg.trainers.controls import write_zero_action_runs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("task")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--epochs", type=int, default=50)
    ap.add_argument("--test-episodes", type=int, default=10)
    ap.add_argument("--steps-per-epoch", type=int, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    steps = args.steps_per_epoch or 50 * 2 * horizon(args.task)
    for d in write_zero_action_runs(args.root, args.task, args.seeds, args.epochs, steps,
                                    test_episodes=args.test_episodes):
        logging.info("wrote %s", d / "metrics.jsonl")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
