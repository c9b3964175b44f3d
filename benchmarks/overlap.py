"""Wall time per cycle of the synchronous loop and of collection overlapped with learning
(``env.collection=sync`` vs ``overlap``), measured in the same run, and their ratio.

Each trainer is built by :func:`~torchrl_hcg.trainers.build_trainer` from the recipe's config
(``recipes/config``, composed by hydra as ``recipes/ddpg_hcg.py`` does) at a scale preset, with
``env.collection`` the only difference between the two, and trains one epoch of ``--cycles``
cycles. A cycle's wall time runs from one ``on_cycle`` callback to the next (collection,
storing, normaliser, hooks, updates); the epoch's first cycle is left out of the medians
(warm-up, and never overlapped: nothing is collected across an evaluation). The learner's wait
for each cycle's episodes is the trainer's ``time/collect_wait_s``. The two modes alternate
within each repeat, in an order that reverses from repeat to repeat (shared machines are
noisy); the printed numbers are medians over all measured cycles of all repeats, and the
ratio is median(overlap) / median(sync). Nothing asserts on timings.

Usage::

    .venv/bin/python benchmarks/overlap.py                                   # FetchPush-v4, scale=w2
    .venv/bin/python benchmarks/overlap.py --scale paper --cycles 3 --repeats 1 --set replay.size=200000
    .venv/bin/python benchmarks/overlap.py --quick                            # smoke mode, PointMassGoal-v0
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # torchrl's storage-init INFO lines
os.environ.setdefault("RL_WARNINGS", "False")

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from torchrl_hcg.utils.provenance import cpu_info, load_average  # noqa: E402

MODES = ("sync", "overlap")


def cpu_model() -> str:
    """The CPU's model name (:func:`torchrl_hcg.utils.provenance.cpu_info`)."""
    return cpu_info()["model"]


def load() -> str:
    """The 1, 5 and 15 minute load averages."""
    avg = load_average()
    return " ".join(f"{x:.2f}" for x in avg) if avg else "n/a"


def compose(scale: str, env: str, mode: str, cycles: int, extra: list[str]) -> Any:
    """The recipe's config at ``scale`` for one epoch of ``cycles`` cycles, in ``mode``."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from torchrl_hcg.trainers.config import register_configs

    register_configs()
    overrides = [f"scale={scale}", f"env.name={env}", f"env.collection={mode}", "trainer.epochs=1",
                 f"trainer.cycles_per_epoch={cycles}", "trainer.checkpoint_every=0", *extra]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = hydra_compose(config_name="ddpg_hcg", overrides=overrides)
    cfg.trainer.test_episodes = cfg.trainer.eval_envs  # one evaluation round: the epoch's end is not timed
    return cfg


def measure(cfg: Any) -> dict[str, Any]:
    """Trains one epoch and returns each cycle's wall time and wait for episodes (seconds)."""
    from torchrl_hcg.trainers import build_trainer

    torch.set_num_threads(int(cfg.threads))  # as the recipe (torchrl_hcg/trainers/run.py)
    marks: list[float] = []
    waits: list[float] = []

    def on_cycle(trainer: Any) -> None:
        marks.append(time.perf_counter())
        waits.append(trainer._wait_s)  # cumulative over the epoch

    trainer = build_trainer(cfg, on_cycle=on_cycle)
    threads = torch.get_num_threads()  # a multiprocess collector may have lowered it
    try:
        t0 = time.perf_counter()
        trainer.train()
    finally:
        trainer.collector.shutdown()
    cycle_s = [b - a for a, b in zip([t0, *marks[:-1]], marks)]
    wait_s = [b - a for a, b in zip([0.0, *waits[:-1]], waits)]
    return {"cycle_s": cycle_s, "wait_s": wait_s, "learner_threads": threads,
            "collector": type(trainer.collector).__name__}


def run(args: argparse.Namespace) -> dict[str, Any]:
    info = {"cpu": cpu_model(), "cores": os.cpu_count(), "load_start": load(), "torch": torch.__version__,
            "env": args.env, "scale": args.scale, "cycles": args.cycles, "repeats": args.repeats, "set": args.set}
    print(f"CPU: {info['cpu']} ({info['cores']} cores); load {info['load_start']}")
    print(f"{args.env}, scale={args.scale}, {args.cycles} cycles x {args.repeats} repeats, overrides {args.set}")
    results: dict[str, list[dict]] = {m: [] for m in MODES}
    for r in range(args.repeats):
        for mode in MODES if r % 2 == 0 else MODES[::-1]:
            cfg = compose(args.scale, args.env, mode, args.cycles, args.set)
            out = measure(cfg)
            results[mode].append(out)
            steady = out["cycle_s"][1:]
            print(f"  repeat {r} {mode:8s} {out['collector']:18s} learner threads {out['learner_threads']}: "
                  f"cycles {' '.join(f'{c:.2f}' for c in out['cycle_s'])} s; waits "
                  f"{' '.join(f'{w:.2f}' for w in out['wait_s'])} s; median {statistics.median(steady):.2f} s; "
                  f"load {load()}")
    summary = {}
    for mode in MODES:
        steady = [c for out in results[mode] for c in out["cycle_s"][1:]]
        waits = [w for out in results[mode] for w in out["wait_s"][1:]]
        summary[mode] = {"cycle_s": statistics.median(steady), "wait_s": statistics.median(waits),
                         "first_cycle_s": statistics.median(out["cycle_s"][0] for out in results[mode])}
    ratio = summary["overlap"]["cycle_s"] / summary["sync"]["cycle_s"]
    print("\nmode     median s/cycle  median wait s/cycle  first cycle s")
    for mode in MODES:
        s = summary[mode]
        print(f"{mode:8s} {s['cycle_s']:14.3f} {s['wait_s']:20.3f} {s['first_cycle_s']:14.3f}")
    print(f"overlap/sync wall time per cycle: {ratio:.3f}   (load at the end {load()})")
    info.update(load_end=load(), summary=summary, ratio=ratio, results=results)
    return info


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="FetchPush-v4")
    p.add_argument("--scale", default="w2", choices=("baselines", "w2", "paper"))
    p.add_argument("--cycles", type=int, default=6, help="cycles of the measured epoch (the first is left out)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--set", nargs="*", default=[], help="more config overrides, e.g. replay.kind=her")
    p.add_argument("--quick", action="store_true", help="smoke mode: PointMassGoal-v0, 3 cycles, 1 repeat")
    p.add_argument("--json", type=Path, help="write the machine, every cycle and the summary to this file")
    args = p.parse_args()
    if args.quick:
        args.env, args.cycles, args.repeats = "PointMassGoal-v0", 3, 1
    out = run(args)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
