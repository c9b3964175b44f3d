"""The learner on each device: updates/s and samples/s of ``trainer.update()`` and env steps/s of
``trainer.collect()``, per replay kind, on the cpu and (where CUDA is available) on the GPU.

Every trainer is built by :func:`~torchrl_hcg.trainers.build_trainer` with ``device=`` set and
nothing else changed (the recipe's fp32 update; ``--compile`` adds the ``optim.compile=true``
update, ``--fast`` fused Adam with block sampling). The replay buffer of each trainer is filled
with the same collected episodes and normaliser statistics before anything is timed; each
measurement is repeated and the printed number is the median. A GPU measurement ends with
``torch.cuda.synchronize()``. Nothing asserts on timings.

Usage::

    .venv/bin/python benchmarks/device.py                       # cpu, and cuda if available
    .venv/bin/python benchmarks/device.py --quick --devices cpu # smoke mode (< 1 min)
    .venv/bin/python benchmarks/device.py --devices cuda --batches 256 5120 --compile --json gpu.json
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # torchrl's storage-init INFO lines
os.environ.setdefault("RL_WARNINGS", "False")

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

logger = logging.getLogger("benchmarks.device")
KINDS = ("her", "hcg", "ebp", "cher")


def config(env_id: str, kind: str, device: str, batch: int, updates: int, optim: dict) -> dict:
    """The benchmark's trainer config: the recipe's defaults but for the sizes below."""
    return {
        "seed": 0,
        "device": device,
        "env": {"name": env_id},
        "replay": {"kind": kind, "size": 200_000},
        "ebp": {"energy": "constant"},  # FetchReach has no object energy
        "optim": dict(optim),
        "trainer": {"updates_per_cycle": updates, "batch_size": batch, "test_episodes": 1, "checkpoint_every": 0},
    }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(trainer: Any, what: str, calls: int) -> float:
    """``updates/s`` (``what="update"``) or env ``steps/s`` (``"collect"``) over ``calls`` calls."""
    device = trainer.device
    _sync(device)
    t0 = time.perf_counter()
    if what == "update":
        g0 = trainer.counters.grad_steps
        for _ in range(calls):
            trainer.update()
        count = trainer.counters.grad_steps - g0
    else:
        s0 = trainer.counters.env_steps
        for _ in range(calls):
            trainer.collect()
        count = trainer.counters.env_steps - s0
    _sync(device)
    return count / (time.perf_counter() - t0)


def run(args: argparse.Namespace) -> list[dict]:
    from torchrl_hcg.trainers import build_trainer

    optims = {"fp32": {}}
    if args.fast:
        optims["fp32-fast"] = {"fused": True, "sample_block": True}
    if args.compile:
        optims["fp32-compile"] = {"fused": True, "sample_block": True, "compile": True}
    episodes, norm_state, rows = [], None, []
    for device in args.devices:
        for kind in args.kinds:
            for batch in args.batches:
                for mode, optim in optims.items():
                    trainer = build_trainer(config(args.env, kind, device, batch, args.updates, optim))
                    if not episodes:  # one set of episodes and statistics for every trainer
                        for _ in range(max(1, args.prefill // trainer.config.episodes_per_cycle)):
                            episodes.append(trainer.collect().cpu())
                        norm_state = {k: v.cpu() for k, v in trainer.normalizer.state_dict().items()}
                    else:
                        for eps in episodes:
                            trainer.replay_buffer.extend(eps.to(trainer.device))
                        trainer.normalizer.load_state_dict(norm_state)
                    for hook in trainer.hooks:  # HCG: the index of the filled buffer, a fitted curriculum
                        if hasattr(hook, "rebuild"):
                            hook.rebuild(trainer)
                            hook.update_curriculum()
                    trainer.update()  # warm-up (and the compilation)
                    if mode.endswith("compile"):
                        trainer.update()
                    ups = [measure(trainer, "update", args.calls) for _ in range(args.repeats)]
                    row = {"device": str(trainer.device), "kind": kind, "batch": batch, "mode": mode,
                           "updates_per_s": statistics.median(ups), "samples_per_s": statistics.median(ups) * batch,
                           "updates_per_s_repeats": ups}
                    if batch == args.batches[0] and mode == "fp32":
                        steps = [measure(trainer, "collect", args.collect_calls) for _ in range(args.repeats)]
                        row.update(env_steps_per_s=statistics.median(steps), env_steps_per_s_repeats=steps)
                    rows.append(row)
                    collect = f", collect {row['env_steps_per_s']:7.0f} env steps/s" if "env_steps_per_s" in row else ""
                    logger.info("%7s %4s batch %5d %12s: %8.1f updates/s %10.0f samples/s%s", row["device"], kind,
                                batch, mode, row["updates_per_s"], row["samples_per_s"], collect)
                    trainer.collector.shutdown()
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_devices = ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]
    parser.add_argument("--env", default="FetchReach-v4")
    parser.add_argument("--devices", nargs="+", default=default_devices, help="values of the config's device field")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--batches", nargs="+", type=int, default=[256, 5120])
    parser.add_argument("--updates", type=int, default=40, help="updates_per_cycle: gradient steps per update()")
    parser.add_argument("--calls", type=int, default=3, help="update() calls per measurement")
    parser.add_argument("--collect-calls", type=int, default=5, help="collect() calls (cycles) per measurement")
    parser.add_argument("--prefill", type=int, default=200, help="episodes in every buffer before timing")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--fast", action="store_true", help="also fused Adam + block sampling")
    parser.add_argument("--compile", action="store_true", help="also optim.compile=true (compilation not timed)")
    parser.add_argument("--quick", action="store_true", help="smoke sizes")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.quick:
        args.kinds, args.batches = args.kinds[:2], args.batches[:1]
        args.updates, args.calls, args.collect_calls, args.prefill, args.repeats = 4, 1, 1, 4, 1
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logger.setLevel(logging.INFO)  # this script's table; the libraries' warnings only
    torch.set_num_threads(args.threads)
    rows = run(args)
    if args.json is not None:
        machine = {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
                   "torch": torch.__version__, "threads": args.threads,
                   "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None}
        args.json.write_text(json.dumps({"machine": machine, "args": {k: str(v) for k, v in vars(args).items()},
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
