"""Recall and latency of HCG's neighbour search against the exact Eq. 3 search, per IVF probe count.

    .venv/bin/python benchmarks/neighbour_recall.py                                  # synthetic, 1e6 transitions
    .venv/bin/python benchmarks/neighbour_recall.py --buffer-from PAPER_ROOT/FetchPush-v4/her/seed0
    .venv/bin/python benchmarks/neighbour_recall.py --quick --nprobe 1 2 4 8
    .venv/bin/python benchmarks/neighbour_recall.py --buffer-from RUN --nlist auto 1264 --nprobe 2 4 8 16
    .venv/bin/python benchmarks/neighbour_recall.py --buffer-from RUN --nprobe 2 4 --recall-target 0.9 0.95

Builds the HCG index as a training run does (``max_index_points`` points of the buffer,
K-means and IVF) and, for each ``hcg.ivf_nprobe`` value, queries the same batches of 256
next states as the HCG step does (``gather=False``) and prints recall@n against
``NeighbourIndex.exact_query`` (goal >= 0.9) with the median query time (goal <= 5 ms),
beside the exact neighbours a query has. The recipe's default is ``ivf_nprobe=2``, chosen on
the synthetic episodes, which give far fewer neighbours a query than a run's own buffer:
``--buffer-from RUN`` reads a FetchPush-v4 run folder's stored episodes (its newest
verified checkpoint, memmaps read without pickle). ``--nlist`` rebuilds the IVF index over
the same indexed points with each number of lists (``auto``: the recipe's ``round(sqrt(M))``)
and prints the rebuild time. ``--recall-target`` rebuilds with ``hcg.ivf_recall_target`` and
measures the probes the index chose from its own points' recall. Recall does not depend on
the load; the times do, so the load average is printed with them, and so is the work, which
does not: the stored points a query scans (FAISS's ``indexIVF_stats.ndis``) and the coarse
centroids it is compared with (nlist).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import faiss
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hcg_overhead import _cpu, _exact, _fill, _isa, _load, _recall, _trainer, buffer_episodes, parse_bench_args  # noqa: E402


def _nlist(text: str) -> str:
    if text != "auto" and not (text.isdigit() and int(text) >= 1):
        raise argparse.ArgumentTypeError(f"--nlist takes 'auto' or an int >= 1, got {text!r}")
    return text


def _args(ap) -> None:
    ap.add_argument("--buffer-from", default=None, metavar="RUN",
                    help="the episodes of a FetchPush-v4 run folder's checkpoint instead of synthetic ones")
    ap.add_argument("--nprobe", type=int, nargs="+", default=[1, 2, 4, 8], help="ivf_nprobe values to measure")
    ap.add_argument("--batches", type=int, default=25, help="query batches of 256 next states")
    ap.add_argument("--recall-target", nargs="+", type=float, default=[], metavar="R",
                    help="also rebuild with hcg.ivf_recall_target=R (the index picks its probes from its own points' "
                         "recall) and measure the query at the probes it chose, one row each")
    ap.add_argument("--nlist", nargs="+", type=_nlist, default=["auto"], metavar="N",
                    help="hcg.ivf_nlist values ('auto': round(sqrt(points)), the default), "
                         "each rebuilt over the same points")


def main() -> None:
    args, size, _ = parse_bench_args(__doc__, _args)
    episodes, n_eps, source = buffer_episodes(args.buffer_from, size // 50)
    size = n_eps * 50
    print(f"machine: {_cpu()} ({_isa()}), {torch.get_num_threads()} torch thread(s), load average {_load()}")
    print(f"buffer: {size} transitions ({n_eps} {source} episodes)")
    hcg = _trainer("hcg", size, 0, {})
    _fill(hcg, n_eps, episodes)
    idx = hcg.hooks[0].index
    idx.rebuild(hcg.replay_buffer)
    ni = idx.index
    print(f"index: {idx.num_points} points, {ni.index_type}, n = {ni.num_neighbours}, eps1 = {ni.radius}")
    queries = [hcg.replay_buffer.sample(256)["next"] for _ in range(args.batches)]
    exact = [_exact(idx, nxt) for nxt in queries]  # the indexed points stay the same throughout
    exact_total = None
    rows = []
    for nlist in args.nlist if ni.index_type == "ivf" else ["auto"]:
        if ni.index_type == "ivf":
            ni.ivf_nlist = None if nlist == "auto" else int(nlist)
            ni.recall_target = None
            t0 = time.perf_counter()
            ni.build(ni.states, ni.rel_goals, ni.payload)  # the same points, clusters and seed
            build_s = time.perf_counter() - t0
            lists = ni._search_index.nlist
            print(f"ivf_nlist={nlist}: {lists} lists of {ni.num_points / lists:.0f} points on average, "
                  f"index built in {build_s:.2f} s (K-means and IVF training), load {_load()}")
        settings = [*args.nprobe, *(("target", r) for r in args.recall_target)] if ni.index_type == "ivf" else [None]
        for nprobe in settings:
            target = None
            if isinstance(nprobe, tuple):  # rebuilt with the recall target: it picks the probes
                target = nprobe[1]
                ni.recall_target = target
                t0 = time.perf_counter()
                ni.build(ni.states, ni.rel_goals, ni.payload)
                build_s = time.perf_counter() - t0
                nprobe = ni.nprobe
                print(f"  ivf_recall_target={target}: {nprobe} probes, recall {ni.measured_recall:.3f} on "
                      f"{min(ni.recall_queries, ni.num_points)} of the indexed points, index built in {build_s:.2f} s")
            elif nprobe is not None:
                ni._search_index.nprobe = nprobe
            hits = total = 0
            times = []
            faiss.cvar.indexIVF_stats.reset()
            for nxt, ex in zip(queries, exact):
                t0 = time.perf_counter()
                got = idx.query(nxt, gather=False)
                times.append(time.perf_counter() - t0)
                h, t = _recall(idx, nxt, got, ex)
                hits, total = hits + h, total + t
            stats = faiss.cvar.indexIVF_stats
            scanned = stats.ndis / stats.nq if stats.nq else float("nan")
            exact_total = total
            recall = hits / total if total else float("nan")
            ms = statistics.median(times) * 1e3
            row = {"ivf_nprobe": nprobe, "recall": recall, "query_ms": ms, "query_ms_min": min(times) * 1e3,
                   "load": _load()}
            if nprobe is not None:
                row.update(ivf_nlist=lists, build_s=build_s, scanned_per_query=scanned)
            if target is not None:
                row.update(recall_target=target, own_points_recall=ni.measured_recall)
            rows.append(row)
            work = f", {scanned:.0f} points scanned + {lists} centroids a query" if nprobe is not None else ""
            tag = f" (target {target})" if target is not None else ""
            verdict = "PASS" if recall >= 0.9 else "FAIL"
            print(f"  ivf_nprobe={nprobe}{tag}: recall@n {recall:.3f} (goal >= 0.9 {verdict}), "
                  f"query {ms:.2f} ms median (min {min(times) * 1e3:.2f}; goal <= 5){work}, load {_load()}")
    per_query = exact_total / (256 * len(queries)) if exact_total is not None else float("nan")
    print(f"exact Eq. 3 neighbours a query: {per_query:.2f} (over {len(queries)} x 256 queries)")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": _cpu(), "buffer": source, "transitions": size,
                                               "index_points": idx.num_points, "exact_per_query": per_query,
                                               "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
