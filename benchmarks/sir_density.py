"""HCG's SIR weights of a draw, in chunks (``hcg.density_chunk``) against one pass.

    .venv/bin/python benchmarks/sir_density.py                   # scale=paper draws, both pools
    .venv/bin/python benchmarks/sir_density.py --quick           # 3 repeats, no block draw

At ``scale=paper`` every update draws a batch of 5,120 transitions (``optim.sample_block``
false, the default), so ``HCGSampler.log_weights`` weighs 0.8 x 5,120 x 8 = 32,768 future
candidates (``candidate_pool=future``) or 5,120 x 17 = 87,040 (``pool``: the original, 8
future and 8 stored goals) a call; with ``optim.sample_block=true`` one call a cycle weighs
40 such batches (1.3M or 3.5M candidates). Evaluated in one pass, its ``[N, K]`` float64
densities (K = 64) and their temporaries take ``N x 512`` bytes each: 17 MB, 45 MB, 0.67 GB
or 1.8 GB. Above glibc's 32 MiB ``mmap`` threshold the allocator maps each one fresh from the
kernel and it is faulted in page by page at every call. ``density_chunk`` evaluates the rows
a chunk at a time (the same weights bit for bit, checked here on every call).

Prints, per draw size and pool, the median over interleaved repeats of the CPU seconds (user
+ system) and wall seconds of one cycle's weights (40 calls of a batch, or one block call),
the minor page faults, and the ratio chunked / one pass (goal <= 1). CPU seconds are printed
because they are less sensitive than wall time to other work on the machine; the load
average is printed beside them. Curriculum: a ``ClusterSkewedGMM`` fitted on 200k synthetic
relative goals of FetchPush's scale in 64 clusters (the weights' cost does not depend on
the values).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from torchrl_hcg.data import ClusterSkewedGMM, HCGSampler, NeighbourIndex, ReplayNeighbourIndex
from torchrl_hcg.modules import GoalNormalizer
from torchrl_hcg.utils.provenance import cpu_info, load_average


def _usage() -> tuple[int, float, float]:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_minflt, r.ru_utime + r.ru_stime, r.ru_stime


def _sampler(num_clusters: int, goal_dim: int, chunk: int, seed: int) -> HCGSampler:
    g = torch.Generator().manual_seed(seed)
    goals = torch.randn(200_000, goal_dim, generator=g) * torch.tensor([0.1, 0.1, 0.02])[:goal_dim]
    clusters = torch.randint(0, num_clusters, (200_000,), generator=g)
    gmm = ClusterSkewedGMM(alpha=-0.5)
    gmm.update(goals, clusters, torch.randint(0, num_clusters, (50_000,), generator=g), num_clusters=num_clusters)
    index = ReplayNeighbourIndex(GoalNormalizer(25, goal_dim), NeighbourIndex(num_clusters=num_clusters))
    return HCGSampler(index, curriculum=gmm, density_chunk=chunk)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 repeats, the per-update draws only")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved repeats (default 5, quick 3)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--chunk", type=int, default=16384, help="density_chunk of the chunked calls")
    ap.add_argument("--batch", type=int, default=5120, help="transitions a gradient step (scale=paper: 5120)")
    ap.add_argument("--updates", type=int, default=40, help="gradient steps a cycle (scale=paper: 40)")
    ap.add_argument("--clusters", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (3 if args.quick else 5)
    sampler = _sampler(args.clusters, 3, args.chunk, args.seed)
    print(f"CPU: {cpu_info()['model']}; torch {torch.__version__}, {args.threads} thread(s); "
          f"load average {load_average()}")
    print(f"K = {args.clusters}, density_chunk {args.chunk}, {repeats} repeats; a cycle = {args.updates} draws of "
          f"{args.batch} (sample_block false) or one of {args.updates * args.batch} (sample_block true)")
    g = torch.Generator().manual_seed(args.seed + 1)
    draws = [("per update", args.batch, args.updates)]
    if not args.quick:
        draws.append(("block", args.batch * args.updates, 1))
    for draw, rows, calls in draws:
        for pool, n in (("future", int(rows * 0.8) * 8), ("pool", rows * 17)):
            x = torch.randn(n, 3, generator=g) * 0.1
            rows_ = {"one pass": [], "chunked": []}
            reference = None
            for _ in range(repeats):
                for name, chunk in (("one pass", n + 1), ("chunked", args.chunk)):
                    sampler.density_chunk = chunk
                    f0, c0, s0 = _usage()
                    w0 = time.perf_counter()
                    for _ in range(calls):
                        out = sampler.log_weights(x)
                    wall = time.perf_counter() - w0
                    f1, c1, s1 = _usage()
                    rows_[name].append((c1 - c0, wall, f1 - f0, s1 - s0))
                    if reference is None:
                        reference = out
                    elif not torch.equal(out, reference):
                        raise SystemExit(f"{draw} {pool}: chunked weights differ from one pass")
            med = {k: [statistics.median(r[i] for r in v) for i in range(4)] for k, v in rows_.items()}
            label = f"{draw:10s} {pool:6s} {calls} x {n} candidates"
            for name, (cpu, wall, faults, sys_s) in med.items():
                print(f"  {label}  {name:8s}: cpu {cpu:6.2f} s (system {sys_s:5.2f} s)  wall {wall:6.2f} s  "
                      f"minor faults {faults:>9.0f}  (a cycle)")
            ratio = med["chunked"][0] / med["one pass"][0]
            print(f"  {label}  ratio chunked / one pass (cpu s): {ratio:.2f}  goal <= 1  "
                  f"{'PASS' if ratio <= 1.02 else 'FAIL'}; the same weights bit for bit")
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
