"""HCG's cost over HER on a 1e6-transition Fetch-sized buffer, measured in one run.

    .venv/bin/python benchmarks/hcg_overhead.py            # full: 1e6 transitions
    .venv/bin/python benchmarks/hcg_overhead.py --quick    # 1e5 transitions, fewer repeats

Prints, with the same buffer, networks and batch size:
  (1) one HCG training step (sampler + index query + bound + update) over one HER step,
      median over interleaved repeats of a cycle of 40 steps (goal <= 1.5);
  (2) the neighbour query latency for a batch of 256 and its recall@n against the exact
      Eq. 3 search (goal <= 5 ms with recall >= 0.9);
  (3) the index rebuild time;
  (4) bf16 autocast for the neighbours' forward passes: time and the largest absolute
      difference of the Eq. 6 bound against fp32.
The buffer holds synthetic random-walk episodes with FetchPush-v4's sizes (obs 25, goal 3,
action 4, T 50): trajectory-like data, made in seconds instead of hours of simulation.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import faiss
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _synthetic import random_walk_episodes  # noqa: E402

from torchrl_hcg.objectives.bounds import lipschitz_bound  # noqa: E402
from torchrl_hcg.objectives.hcg import NEIGHBOUR_DTYPES  # noqa: E402
from torchrl_hcg.trainers import build_trainer  # noqa: E402


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _trainer(kind: str, size: int, seed: int, extra: dict, batch: int = 256, optim: dict | None = None):
    cfg = {
        "seed": seed,
        "env": {"name": "FetchPush-v4"},
        "replay": {"kind": kind, "size": size},
        "trainer": {"updates_per_cycle": 40, "batch_size": batch},
        "optim": dict(optim or {}),
        "hcg": extra,
    }
    return build_trainer(cfg)


def _extend(trainer, n_episodes: int) -> None:
    """Writes ``n_episodes`` synthetic FetchPush-sized episodes, 2,000 at a time."""
    rb = trainer.replay_buffer
    for i in range(0, n_episodes, 2000):
        rb.extend(random_walk_episodes(min(2000, n_episodes - i), 50, 25, 3, 4, seed=i))


def _fill(trainer, n_episodes: int) -> None:
    _extend(trainer, n_episodes)
    trainer.normalizer.update_from(trainer.replay_buffer.sample(20_000))


def _time_cycle(trainer) -> float:
    """Seconds per gradient step over one cycle (40 steps, one target update, hooks)."""
    t0 = time.perf_counter()
    trainer.update()
    for hook in trainer.hooks:
        if hasattr(hook, "after_cycle"):
            hook.after_cycle(trainer)
    return (time.perf_counter() - t0) / trainer.config.updates_per_cycle


def parse_bench_args(doc: str, add_args=None):
    """The options both buffer benchmarks share; sets the torch and FAISS thread counts.
    Returns ``(args, buffer size, repeats)``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1e5 transitions and fewer repeats")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=str, default=None)
    ap.add_argument("--neighbour-dtype", default="auto", choices=NEIGHBOUR_DTYPES,
                    help="hcg.neighbour_dtype of the HCG training steps timed; (4) times both")
    if add_args is not None:
        add_args(ap)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    faiss.omp_set_num_threads(args.threads)
    return args, 100_000 if args.quick else 1_000_000, args.repeats or (3 if args.quick else 5)


def _step_args(ap) -> None:
    ap.add_argument("--batch", type=int, default=256,
                    help="trainer.batch_size of the steps timed in (1) (the paper's scale: 5120); (2) queries 256")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto"),
                    help="optim.precision of both trainers (default fp32, the recipe's)")


def main() -> None:
    args, size, repeats = parse_bench_args(__doc__, _step_args)
    n_eps = size // 50
    print(f"machine: {_cpu()}, {torch.get_num_threads()} torch thread(s), faiss threads {args.threads}")
    print(f"torch {torch.__version__}, faiss {faiss.__version__}, python {platform.python_version()}")
    print(f"buffer: {size} transitions ({n_eps} synthetic FetchPush-sized episodes), batch {args.batch}, "
          f"optim.precision={args.precision}")

    optim = {"precision": args.precision}
    her = _trainer("her", size, 0, {}, batch=args.batch, optim=optim)
    hcg = _trainer("hcg", size, 0, {"neighbour_dtype": args.neighbour_dtype}, batch=args.batch, optim=optim)
    _fill(her, n_eps)
    _fill(hcg, n_eps)
    hook = hcg.hooks[0]
    step_dtype = hcg.loss.neighbour_dtype
    print(f"HCG neighbours' forward passes in {step_dtype} (hcg.neighbour_dtype={args.neighbour_dtype})")

    # (3) rebuild time
    builds = []
    for _ in range(2):
        t0 = time.perf_counter()
        hook.index.rebuild(hcg.replay_buffer)
        builds.append(time.perf_counter() - t0)
    hcg.loss.invalidate_cache()
    hook.update_curriculum()  # fit the curriculum so the sampler runs its SIR path

    # (1) training step ratio, interleaved
    _time_cycle(her), _time_cycle(hcg)  # warm-up
    t_her, t_hcg = [], []
    for _ in range(repeats):
        t_her.append(_time_cycle(her))
        t_hcg.append(_time_cycle(hcg))
    m_her, m_hcg = statistics.median(t_her), statistics.median(t_hcg)

    # (2) query latency and recall@n against exact Eq. 3 search
    idx = hook.index
    lat, recalls = [], []
    for _ in range(repeats):
        batch = hcg.replay_buffer.sample(256)
        nxt = batch["next"]
        t0 = time.perf_counter()
        approx = idx.query(nxt)
        lat.append(time.perf_counter() - t0)
        s, g = idx.features(nxt["observation"], nxt["desired_goal"], nxt["achieved_goal"])
        exact = idx.index.exact_query(s, g)
        hits = sum(
            len(set(approx["index"][i][approx["mask"][i]].tolist()) & set(exact["index"][i][exact["mask"][i]].tolist()))
            for i in range(256)
        )
        total = int(exact["mask"].sum())
        recalls.append(hits / total if total else float("nan"))
    nb_per_query = float(exact["mask"].sum(-1).float().mean())

    # (4) bf16 autocast for the neighbours' forward passes
    batch = hcg.replay_buffer.sample(256)
    nb = idx.query(batch["next"])
    ids = nb["index"][nb["mask"]].unique()
    pts = idx.index.payload[ids]
    loss = hcg.loss
    timings = {}
    values = {}
    for dtype in (torch.float32, torch.bfloat16):
        loss.neighbour_dtype = dtype
        loss.target_values(pts)
        t0 = time.perf_counter()
        for _ in range(5):
            q_pi, q_a = loss.target_values(pts)
        timings[str(dtype)] = (time.perf_counter() - t0) / 5
        lookup = torch.full((idx.num_points,), float("nan"))
        lookup[ids] = q_a
        q_nb = torch.zeros(nb["mask"].shape)
        q_nb[nb["mask"]] = lookup[nb["index"][nb["mask"]]]
        values[str(dtype)] = (q_pi, lipschitz_bound(q_nb, nb["distance"], nb["mask"], loss.lipschitz))
    loss.neighbour_dtype = step_dtype
    has = nb["mask"].any(-1)
    bound_err = (
        (values["torch.float32"][1][has] - values["torch.bfloat16"][1][has]).abs().max().item()
        if has.any()
        else float("nan")
    )
    q_err = (values["torch.float32"][0] - values["torch.bfloat16"][0]).abs().max().item()

    rows = [
        ("(1) HCG step / HER step", m_hcg / m_her, "<= 1.5", m_hcg / m_her <= 1.5,
         f"HCG {m_hcg * 1e3:.1f} ms, HER {m_her * 1e3:.1f} ms per gradient step (median of {repeats} cycles of 40)"),
        ("(2) query latency, batch 256 [ms]", statistics.median(lat) * 1e3, "<= 5", statistics.median(lat) * 1e3 <= 5,
         f"index {idx.num_points} points, {idx.index.index_type}, {nb_per_query:.1f} exact neighbours/query"),
        ("(2) recall@n vs exact Eq. 3", statistics.median(recalls), ">= 0.9", statistics.median(recalls) >= 0.9,
         f"n = {idx.index.num_neighbours}, eps1 = {idx.index.radius}"),
        ("(3) index rebuild [s]", statistics.median(builds), "info", True,
         f"K = {idx.index.num_clusters} k-means + IVF"),
        ("(4) bf16/fp32 time, neighbour forwards", timings["torch.bfloat16"] / timings["torch.float32"], "info", True,
         f"{len(ids)} points; max |bound diff| {bound_err:.4f}, max |Q diff| {q_err:.4f}"),
    ]
    print()
    for name, value, goal, ok, note in rows:
        flag = "" if goal == "info" else ("PASS" if ok else "FAIL")
        print(f"{name:40s} {value:9.3f}  goal {goal:7s} {flag:4s}  {note}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({r[0]: {"value": r[1], "goal": r[2], "note": r[4]} for r in rows}, indent=2)
        )


if __name__ == "__main__":
    main()
