"""Training-step cost of each replay kind over HER's, on one buffer size, in one run.

    .venv/bin/python benchmarks/method_cost.py            # 1e6 transitions
    .venv/bin/python benchmarks/method_cost.py --quick    # 1e5 transitions, fewer repeats

For her, ebp, cher and hcg (and, with ``--kinds ... cher_global``, CHER with one
2B -> B selection instead of its default groups) with the default config (batch 256, 40 updates a cycle) on a
FetchPush-sized synthetic buffer (random-walk episodes with lifted "object" goals, see
``_synthetic.py``), prints the seconds per gradient step (sampling + relabelling + loss +
backward + Adam, with the cycle's target update and hooks) and its ratio to HER's,
medians over repeats that interleave the methods. Each method's sampler alone is also
timed (``rb.sample`` per batch), since that is where the methods differ. A fair
comparison of methods in wall-clock reports these ratios next to the success curves.
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hcg_overhead import _cpu, _extend, _time_cycle, parse_bench_args  # noqa: E402

from torchrl_hcg.trainers import build_trainer  # noqa: E402

# cher_global: CHER with one 2B -> B selection instead of B/64 groups of 128 -> 64
KINDS = ("her", "ebp", "cher", "hcg", "cher_global")


def _make(kind: str, size: int, neighbour_dtype: str = "auto"):
    cfg = {"seed": 0, "env": {"name": "FetchPush-v4"}, "replay": {"kind": kind.split("_")[0], "size": size},
           "trainer": {"updates_per_cycle": 40, "batch_size": 256}, "hcg": {"neighbour_dtype": neighbour_dtype}}
    if kind == "cher_global":
        cfg["cher"] = {"grouped": False}
    return build_trainer(cfg)


def _fill(trainer, n_episodes: int) -> None:
    """The buffer, then normaliser statistics from its first 400 stored episodes (not
    through ``rb.sample``, whose CHER selection over 20k draws would be the thing timed)."""
    _extend(trainer, n_episodes)
    trainer.normalizer.update_from(trainer.replay_buffer.storage[:400].reshape(-1))


def _time_sample(trainer, n: int = 20) -> float:
    rb = trainer.replay_buffer
    t0 = time.perf_counter()
    for _ in range(n):
        rb.sample(trainer.config.batch_size)
    return (time.perf_counter() - t0) / n


def main() -> None:
    args, size, repeats = parse_bench_args(
        __doc__, lambda ap: ap.add_argument("--kinds", nargs="+", default=list(KINDS[:4]), choices=KINDS))
    kinds = ["her"] + [k for k in args.kinds if k != "her"]
    print(f"machine: {_cpu()}, {torch.get_num_threads()} torch thread(s); buffer {size} transitions, batch 256")
    trainers = {}
    for kind in kinds:
        t0 = time.perf_counter()
        trainers[kind] = _make(kind, size, args.neighbour_dtype)
        _fill(trainers[kind], size // 50)
        for hook in trainers[kind].hooks:  # HCG: build the index and fit the curriculum once
            if hasattr(hook, "index"):
                hook.index.rebuild(trainers[kind].replay_buffer)
                trainers[kind].loss.invalidate_cache()
                hook.update_curriculum()
        print(f"  {kind}: buffer filled in {time.perf_counter() - t0:.1f} s", flush=True)
    for t in trainers.values():  # warm-up
        _time_cycle(t)
    step = {k: [] for k in kinds}
    sample = {k: [] for k in kinds}
    for r in range(repeats):
        order = kinds if r % 2 == 0 else kinds[::-1]
        for k in order:
            step[k].append(_time_cycle(trainers[k]))
            sample[k].append(_time_sample(trainers[k]))
        print(f"  repeat {r + 1}/{repeats} done", flush=True)
    med = {k: statistics.median(v) for k, v in step.items()}
    med_s = {k: statistics.median(v) for k, v in sample.items()}
    print("| method | ms per gradient step | / HER | ms per rb.sample(256) | / HER |")
    print("|---|---|---|---|---|")
    for k in kinds:
        print(f"| {k} | {1e3 * med[k]:.1f} | {med[k] / med['her']:.2f} | "
              f"{1e3 * med_s[k]:.2f} | {med_s[k] / med_s['her']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"size": size, "step_s": step, "sample_s": sample}, indent=1))


if __name__ == "__main__":
    main()
