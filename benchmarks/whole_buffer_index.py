"""The HCG neighbour index over the whole buffer (``hcg.max_index_points: null``, issue 22).

Fills an episode buffer with trajectory-like FetchPush-sized episodes (25-d state, 3-d goal,
T = 50; ``_synthetic.random_walk_episodes``), builds the index capped at 100k points and over
the whole buffer (every transition under its original goal and once under a hindsight goal at
the default ``hindsight_fraction`` 0.5, M = 2N), and reports for each: the rebuild time, the
query time of a batch of 256 next augmented states (median of ``--repeats``), and recall@8
against the exact Eq. 3 search (:meth:`NeighbourIndex.exact_query`) of the same 256 queries,
at several ``nprobe`` (and with ``--search range``, :class:`NeighbourIndex`'s ``search="range"``).

    nice -n 10 .venv/bin/python benchmarks/whole_buffer_index.py --episodes 10000   # M = 1e6
"""
from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

import faiss
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _synthetic import random_walk_episodes  # noqa: E402

from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex, make_episode_buffer  # noqa: E402
from torchrl_hcg.modules import GoalNormalizer  # noqa: E402
from torchrl_hcg.utils.provenance import cpu_info  # noqa: E402

logger = logging.getLogger("whole_buffer_index")
T, DS, DG, DA = 50, 25, 3, 4


def _cpu() -> str:
    return cpu_info()["model"]


def bench(rb, eps, norm, max_points: int | None, nprobes: list[int], repeats: int, search: str = "knn") -> None:
    index = ReplayNeighbourIndex(norm, NeighbourIndex(seed=0, search=search), max_points=max_points,
                                 generator=torch.Generator().manual_seed(1))
    t0 = time.perf_counter()
    index.rebuild(rb)
    build = time.perf_counter() - t0
    ni = index.index
    nlist = getattr(ni._search_index, "nlist", "-")
    logger.info("max_points=%s: M=%d, %s index, nlist=%s, search=%s, rebuild %.2f s", max_points, index.num_points,
                ni.index_type, nlist, search, build)
    n = eps.shape[0]
    g = torch.Generator().manual_seed(2)
    qe, qt = torch.randint(n, (256,), generator=g), torch.randint(T, (256,), generator=g)
    q = TensorDict({"observation": eps["next", "observation"][qe, qt], "desired_goal": eps["desired_goal"][qe, qt],
                    "achieved_goal": eps["next", "achieved_goal"][qe, qt]}, [256])
    s, gf = index.td_features(q)
    t0 = time.perf_counter()
    exact = ni.exact_query(s, gf)
    logger.info("  exact Eq. 3 search of 256 queries: %.2f s, mean neighbours %.2f", time.perf_counter() - t0,
                exact["mask"].sum(-1).float().mean())
    for nprobe in nprobes if ni.index_type == "ivf" else nprobes[:1]:
        if ni.index_type == "ivf":
            ni._search_index.nprobe = nprobe
        lat = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            got = ni.query(s, gf, gather=False)
            lat.append(time.perf_counter() - t0)
        hits = total = 0
        for i in range(256):
            want = set(exact["index"][i][exact["mask"][i]].tolist())
            hits += len(want & set(got["index"][i][got["mask"][i]].tolist()))
            total += len(want)
        logger.info("  nprobe=%d: 256 queries median %.1f ms (min %.1f), recall@8 %.3f, mean neighbours %.2f",
                    nprobe, 1e3 * statistics.median(lat), 1e3 * min(lat), hits / total if total else float("nan"),
                    got["mask"].sum(-1).float().mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=10_000, help="stored episodes of T = 50 (10,000: M = 1e6)")
    ap.add_argument("--capped", type=int, default=100_000, help="the capped index to compare (0: skip)")
    ap.add_argument("--nprobe", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--search", nargs="+", default=["knn"], choices=["knn", "range"],
                    help="NeighbourIndex search modes to measure (knn: the recipe's)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logger.info("CPU: %s; torch threads %d, FAISS threads %d", _cpu(), torch.get_num_threads(),
                faiss.omp_get_max_threads())
    eps = random_walk_episodes(args.episodes, T, DS, DG, DA, seed=0)
    rb = make_episode_buffer(capacity=args.episodes * T, horizon=T)
    rb.extend(eps)
    norm = GoalNormalizer(DS, DG)
    norm.update(eps["observation"].reshape(-1, DS), eps["desired_goal"].reshape(-1, DG),
                eps["achieved_goal"].reshape(-1, DG))
    for search in args.search:
        if args.capped:
            bench(rb, eps, norm, args.capped, args.nprobe[:1], args.repeats, search)
        bench(rb, eps, norm, None, args.nprobe, args.repeats, search)


if __name__ == "__main__":
    main()
