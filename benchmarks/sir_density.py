"""HCG's SIR weights for a whole update block, in chunks (``hcg.density_chunk``) against one pass.

    .venv/bin/python benchmarks/sir_density.py                   # the paper-scale block, both pools
    .venv/bin/python benchmarks/sir_density.py --quick           # a 10x smaller block, 3 repeats

``trainer.update()`` draws one block of ``updates_per_cycle x batch_size`` transitions a
cycle (40 x 5,120 = 204,800 at ``scale=paper``), so ``HCGSampler.log_weights`` sees
204,800 x 0.8 x 8 = 1.3M future candidates (``candidate_pool=future``) or 204,800 x 17 =
3.5M (``pool``: the original, 8 future and 8 stored goals) at once. Its ``[N, K]`` float64
densities (K = 64) and their temporaries are then 0.67-1.8 GB each, which the allocator maps
fresh from the kernel at every call and faults in page by page. ``density_chunk`` evaluates
the rows a chunk at a time (the same weights bit for bit, checked here on every call).

Prints, per pool, the median over interleaved repeats of the CPU seconds (user + system) and
the wall seconds of one call, the minor page faults, and the ratio chunked / one pass
(goal < 1). CPU seconds are printed because they are less sensitive than wall time to other
work on the machine; the load average is printed beside them. Curriculum: a
``ClusterSkewedGMM`` fitted on 200k synthetic relative goals of FetchPush's scale in 64
clusters (the weights' cost does not depend on the values).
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
    ap.add_argument("--quick", action="store_true", help="a 10x smaller block and 3 repeats")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved repeats (default 5, quick 3)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--chunk", type=int, default=16384, help="density_chunk of the chunked calls")
    ap.add_argument("--clusters", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (3 if args.quick else 5)
    block = 40 * 5120 // (10 if args.quick else 1)
    sampler = _sampler(args.clusters, 3, args.chunk, args.seed)
    print(f"CPU: {cpu_info()['model']}; torch {torch.__version__}, {args.threads} thread(s); "
          f"load average {load_average()}")
    print(f"block of {block} transitions, K = {args.clusters}, density_chunk {args.chunk}, {repeats} repeats")
    g = torch.Generator().manual_seed(args.seed + 1)
    for pool, n in (("future", int(block * 0.8) * 8), ("pool", block * 17)):
        x = torch.randn(n, 3, generator=g) * 0.1
        rows = {"one pass": [], "chunked": []}
        reference = None
        for _ in range(repeats):
            for name, chunk in (("one pass", n + 1), ("chunked", args.chunk)):
                sampler.density_chunk = chunk
                f0, c0, s0 = _usage()
                w0 = time.perf_counter()
                out = sampler.log_weights(x)
                wall = time.perf_counter() - w0
                f1, c1, s1 = _usage()
                rows[name].append((c1 - c0, wall, f1 - f0, s1 - s0))
                if reference is None:
                    reference = out
                elif not torch.equal(out, reference):
                    raise SystemExit(f"{pool}: chunked weights differ from one pass")
        med = {k: [statistics.median(r[i] for r in v) for i in range(4)] for k, v in rows.items()}
        for name, (cpu, wall, faults, sys_s) in med.items():
            print(f"  {pool:6s} {n:>9d} candidates  {name:8s}: cpu {cpu:6.2f} s (system {sys_s:5.2f} s)  "
                  f"wall {wall:6.2f} s  minor faults {faults:>9.0f}")
        ratio = med["chunked"][0] / med["one pass"][0]
        print(f"  {pool:6s} ratio chunked / one pass (cpu s): {ratio:.2f}  goal < 1  "
              f"{'PASS' if ratio < 1 else 'FAIL'}; the same weights bit for bit")
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
