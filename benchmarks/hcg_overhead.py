"""HCG's cost over HER on a 1e6-transition Fetch-sized buffer, measured in one run.

    .venv/bin/python benchmarks/hcg_overhead.py                    # full: 1e6 transitions, batch 256
    .venv/bin/python benchmarks/hcg_overhead.py --batch 256 5120   # also the paper's batch
    .venv/bin/python benchmarks/hcg_overhead.py --quick            # 1e5 transitions, fewer repeats

Prints, with the same buffer, networks and batch size, each ratio beside its goal:
  (1) one HCG training step (sampler + index query + bound + update) over one HER step,
      median over interleaved repeats of a cycle of 40 steps, for each ``--batch``
      (goal <= 1.5; the paper's batch, 5120, counts most); with ``--parts``, where the HCG
      step's extra time goes (sampler, SIR draw, bound terms, query, neighbours' values);
      with ``--sample-block both``, also both steps with ``optim.sample_block`` (a cycle's
      batches in one draw; HCG's neighbour search and neighbours' target values once per
      target update, ``HCGDDPGLoss.prefetch``);
  (2) the neighbour query latency for a batch of 256 as the HCG step calls it (index,
      distance and mask, ``gather=False``) and its recall@n against the exact Eq. 3
      search (goal <= 5 ms with recall >= 0.9); info rows: the same query gathering the
      neighbours' inputs and payload, the query of the largest ``--batch``, and recall with
      ``search="range"`` and with ``ivf_nprobe`` 1;
  (3) the index rebuild time;
  (4) bf16 autocast for the neighbours' forward passes: time and the largest absolute
      difference of the Eq. 6 bound against fp32.
The buffer holds synthetic random-walk episodes with FetchPush-v4's sizes (obs 25, goal 3,
action 4, T 50): trajectory-like data, made in seconds instead of hours of simulation. They
give far fewer neighbours a query than a run's own buffer (0.17 against 2.2-3.2 at the
paper's scale), so the neighbours' share of the step is undercounted; ``--buffer-from RUN``
fills the buffers with a FetchPush-v4 run folder's stored episodes instead (its newest
verified checkpoint, read as memmaps without pickle):

    .venv/bin/python benchmarks/hcg_overhead.py --batch 256 5120 --buffer-from PAPER_ROOT/FetchPush-v4/her/seed0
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
import yaml
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _synthetic import random_walk_episodes  # noqa: E402

from torchrl_hcg.data.neighbour_index import SEARCH_MODES  # noqa: E402
from torchrl_hcg.functional import augmented_distance  # noqa: E402
from torchrl_hcg.objectives.bounds import lipschitz_bound  # noqa: E402
from torchrl_hcg.objectives.hcg import NEIGHBOUR_DTYPES  # noqa: E402
from torchrl_hcg.trainers import build_trainer  # noqa: E402
from torchrl_hcg.trainers.checkpoint import CheckpointDir, check_memmap_files  # noqa: E402
from torchrl_hcg.utils.provenance import cpu_info, load_average  # noqa: E402


def _cpu() -> str:
    return cpu_info()["model"]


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


def _isa() -> str:
    """The widest x86 vector extension of this CPU (``avx512f``, ``avx2`` or ``-``)."""
    return next((f for f in ("avx512f", "avx2") if f in cpu_info()["isa"]), "-")


def _load() -> str:
    load = load_average()
    return " ".join(f"{x:.2f}" for x in load) if load else "-"


def _exact(idx, nxt):
    """The exact Eq. 3 search's neighbours of the next states ``nxt`` in the HCG index ``idx``."""
    s, g = idx.features(nxt["observation"], nxt["desired_goal"], nxt["achieved_goal"])
    return idx.index.exact_query(s, g)


def _recall(idx, nxt, approx, exact=None) -> tuple[int, int]:
    """``(hits, total)``: how many of the exact Eq. 3 search's neighbours of the queries a query
    result ``approx`` found, and how many there are (``exact``: that search's result, if done)."""
    exact = _exact(idx, nxt) if exact is None else exact
    hits = sum(
        len(set(approx["index"][i][approx["mask"][i]].tolist()) & set(exact["index"][i][exact["mask"][i]].tolist()))
        for i in range(exact.shape[0])
    )
    return hits, int(exact["mask"].sum())


def _topk_query(ni, states: torch.Tensor, rel_goals: torch.Tensor) -> torch.Tensor:
    """The search of ``NeighbourIndex.query`` before 17 Dec 2026, for a same-run reference: the
    ``candidate_factor * n`` embedded nearest candidates (FAISS top-k), all reranked by Eq. 3,
    top ``n`` (returns the indices)."""
    k_n = ni.num_neighbours
    n_cand = min(ni.num_points, ni.candidate_factor * k_n)
    _, cand = ni._search_index.search(ni._embed(states, rel_goals).numpy(), n_cand)
    cand = torch.from_numpy(cand.astype("int64"))
    safe = cand.clamp_min(0)
    dist = augmented_distance(states, rel_goals, ni.states[safe], ni.rel_goals[safe], ni.state_weight)
    dist = dist.masked_fill((cand < 0) | ~(dist < ni.radius), float("inf"))
    dist, pos = dist.topk(min(k_n, n_cand), dim=1, largest=False, sorted=True)
    return cand.gather(1, pos).masked_fill(torch.isinf(dist), -1)


def _use_previous_hcg(trainer) -> None:
    """Makes an HCG trainer compute as before 17 Dec 2026 (``--compare-previous``): the SIR
    weights' float32 Cholesky solves (``density_impl="cholesky32"``) and the neighbour search
    of :func:`_topk_query` in ``NeighbourIndex.query`` (the same numbers, the old costs)."""
    trainer.replay_buffer.sampler.density_impl = "cholesky32"
    ni = trainer.hooks[0].index.index

    def search(q_states, q_goals, exclude):
        k_n = ni.num_neighbours
        n_cand = min(ni.num_points, ni.candidate_factor * k_n)
        _, cand = ni._search_index.search(ni._embed(q_states, q_goals).numpy(), n_cand)
        cand = torch.from_numpy(cand.astype("int64"))
        safe = cand.clamp_min(0)
        dist = augmented_distance(q_states, q_goals, ni.states[safe], ni.rel_goals[safe], ni.state_weight)
        invalid = (cand < 0) | ~(dist < ni.radius)
        if exclude is not None:
            invalid |= cand == exclude.view(-1, 1)
        return ni._select(cand, dist.masked_fill(invalid, float("inf")))

    ni._search_neighbours = search


def _extend(trainer, n_episodes: int, episodes: TensorDict | None = None) -> None:
    """Writes ``n_episodes`` episodes, 2,000 at a time: synthetic FetchPush-sized ones, or the
    first of ``episodes`` (a run's stored episodes, :func:`_run_episodes`)."""
    rb = trainer.replay_buffer
    for i in range(0, n_episodes, 2000):
        n = min(2000, n_episodes - i)
        rb.extend(random_walk_episodes(n, 50, 25, 3, 4, seed=i) if episodes is None else episodes[i:i + n])


def _fill(trainer, n_episodes: int, episodes: TensorDict | None = None) -> None:
    _extend(trainer, n_episodes, episodes)
    trainer.normalizer.update_from(trainer.replay_buffer.sample(20_000))


def _index_and_curriculum(trainer) -> None:
    """Builds an HCG trainer's index from its buffer and fits its curriculum, as the run's hook would."""
    trainer.hooks[0].index.rebuild(trainer.replay_buffer)
    trainer.loss.invalidate_cache()
    trainer.hooks[0].update_curriculum()


def buffer_episodes(run_dir: str | None, n_episodes: int) -> tuple[TensorDict | None, int, str]:
    """``(episodes, how many to write, what they are)`` for ``--buffer-from``: ``None`` and
    synthetic episodes without a run folder, else the run's stored episodes (at most
    ``n_episodes`` of them are written)."""
    if run_dir is None:
        return None, n_episodes, "synthetic FetchPush-sized"
    episodes = _run_episodes(run_dir)
    run = "/".join(Path(run_dir).resolve().parts[-3:])  # task/method/seed, no machine path
    return (episodes, min(n_episodes, episodes.shape[0]),
            f"stored FetchPush-v4 (the first of the {episodes.shape[0]} in {run}'s checkpoint)")


def _run_episodes(run_dir: str) -> TensorDict:
    """The episodes stored in a FetchPush-v4 run folder's newest verified checkpoint (``--buffer-from``):
    memmaps read without pickle, the keys the synthetic episodes have."""
    gen, _ = CheckpointDir(run_dir).find()  # refuses a generation whose files fail the manifest
    rows_dir = gen / "replay_buffer" / "rows"
    check_memmap_files(rows_dir)
    rows = TensorDict.load_memmap(rows_dir, allow_pickle=False, robust_key=True)
    keys = random_walk_episodes(1, 50, 25, 3, 4, seed=0).keys(True, True)
    rows = rows.select(*keys)
    if tuple(rows.shape[1:]) != (50,) or rows["observation"].shape[-1] != 25:
        raise SystemExit(f"--buffer-from {run_dir}: episodes of shape {tuple(rows.shape)} and observation size "
                         f"{rows['observation'].shape[-1]}; expected FetchPush-v4's [N, 50] with 25")
    return rows


def _field(item: str) -> tuple[str, object]:
    """``"bound_values=all"`` -> ``("bound_values", "all")``, the value read as YAML (``5`` a number)."""
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise SystemExit(f"--compare-hcg {item!r}: expected FIELD=VALUE, e.g. bound_values=all")
    return key, yaml.safe_load(value)


def _time_cycle(trainer) -> float:
    """Seconds per gradient step over one cycle (40 steps, one target update, hooks)."""
    t0 = time.perf_counter()
    trainer.update()
    for hook in trainer.hooks:
        if hasattr(hook, "after_cycle"):
            hook.after_cycle(trainer)
    return (time.perf_counter() - t0) / trainer.config.updates_per_cycle


class _PartTimer:
    """Accumulates the wall time of some methods of some objects (instance attributes that
    wrap the bound methods, removed by :meth:`close`); :meth:`per_step` gives ms per gradient
    step of the cycles timed while :attr:`on`."""

    def __init__(self, parts: dict[str, tuple[object, str]]) -> None:
        self.total = {name: 0.0 for name in parts}
        self.steps = 0
        self.on = False
        self._patched = []
        for name, (obj, method) in parts.items():
            fn = getattr(obj, method)

            def timed(*a, _fn=fn, _name=name, **k):
                if not self.on:
                    return _fn(*a, **k)
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    self.total[_name] += time.perf_counter() - t0

            setattr(obj, method, timed)
            self._patched.append((obj, method))

    def per_step(self) -> dict[str, float]:
        return {name: 1e3 * t / max(self.steps, 1) for name, t in self.total.items()}

    def reset(self) -> None:
        self.total = dict.fromkeys(self.total, 0.0)
        self.steps = 0

    def close(self) -> None:
        for obj, method in self._patched:
            delattr(obj, method)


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
    ap.add_argument("--batch", type=int, nargs="+", default=[256],
                    help="trainer.batch_size of the steps timed in (1), one row each (the paper's scale: 5120); "
                         "(2) queries 256 and the largest")
    ap.add_argument("--search", default="knn", choices=SEARCH_MODES,
                    help="NeighbourIndex.search of the HCG steps timed (knn: the recipe's)")
    ap.add_argument("--ivf-nprobe", type=int, default=None, help="hcg.ivf_nprobe (default: the recipe's, 2)")
    ap.add_argument("--compare-previous", action="store_true",
                    help="(1) also times a third trainer computing HCG as before 17 Dec 2026 (SIR weights and "
                         "neighbour search), interleaved with the other two")
    ap.add_argument("--buffer-from", default=None, metavar="RUN",
                    help="fill the buffers with the episodes a FetchPush-v4 run folder's checkpoint holds (e.g. a "
                         "scale=paper run: real neighbour densities) instead of synthetic random walks")
    ap.add_argument("--compare-hcg", nargs="+", default=None, metavar="FIELD=VALUE",
                    help="(1) also times an HCG trainer with these hcg.* settings (e.g. bound_values=all), "
                         "interleaved with the others, and prints its ratio to the default HCG step")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto"),
                    help="optim.precision of both trainers (default fp32, the recipe's)")
    ap.add_argument("--sample-block", default="off", choices=("off", "on", "both"),
                    help="optim.sample_block of the trainers timed in (1): off (default, the recipe's), on (a "
                         "cycle's batches drawn in one call; HCG searches and computes the neighbours' values "
                         "once per target update), or both (HER and HCG each way, interleaved: four trainers)")
    ap.add_argument("--parts", action="store_true",
                    help="(1) also prints where an HCG step's time goes, in ms per gradient step of the timed "
                         "cycles: its sampler (of which the curriculum's SIR draw and the p_he count), Eq. 6's "
                         "bound terms (of which the neighbour query and the neighbours' target values), beside "
                         "HER's sampler (the timers add a few microseconds a call)")


def main() -> None:
    args, size, repeats = parse_bench_args(__doc__, _step_args)
    episodes, n_eps, source = buffer_episodes(args.buffer_from, size // 50)
    size = n_eps * 50
    print(f"machine: {_cpu()} ({_isa()}), {torch.get_num_threads()} torch thread(s), faiss threads {args.threads}, "
          f"load average {_load()}")
    print(f"torch {torch.__version__}, faiss {faiss.__version__}, python {platform.python_version()}")
    print(f"buffer: {size} transitions ({n_eps} {source} episodes), batch {args.batch}, "
          f"optim.precision={args.precision}, optim.sample_block={args.sample_block}")

    optim = {"precision": args.precision, "sample_block": args.sample_block == "on"}
    extra = {"neighbour_dtype": args.neighbour_dtype}
    if args.ivf_nprobe is not None:
        extra["ivf_nprobe"] = args.ivf_nprobe
    her = _trainer("her", size, 0, {}, batch=args.batch[0], optim=optim)
    hcg = _trainer("hcg", size, 0, extra, batch=args.batch[0], optim=optim)
    _fill(her, n_eps, episodes)
    _fill(hcg, n_eps, episodes)
    blocks = {}
    if args.sample_block == "both":  # the same two trainers with optim.sample_block, interleaved with them
        blocks = {"her_block": _trainer("her", size, 0, {}, batch=args.batch[0], optim={**optim, "sample_block": True}),
                  "hcg_block": _trainer("hcg", size, 0, extra, batch=args.batch[0],
                                        optim={**optim, "sample_block": True})}
        for t in blocks.values():
            _fill(t, n_eps, episodes)
        _index_and_curriculum(blocks["hcg_block"])
    prev = None
    if args.compare_previous:
        prev = _trainer("hcg", size, 0, extra, batch=args.batch[0], optim=optim)
        _fill(prev, n_eps, episodes)
        _use_previous_hcg(prev)
        _index_and_curriculum(prev)
    other, other_name = None, None
    if args.compare_hcg:
        settings = dict(_field(item) for item in args.compare_hcg)
        other_name = " ".join(f"hcg.{k}={v}" for k, v in settings.items())
        other = _trainer("hcg", size, 0, {**extra, **settings}, batch=args.batch[0], optim=optim)
        _fill(other, n_eps, episodes)
        _index_and_curriculum(other)
    hook = hcg.hooks[0]
    idx = hook.index
    idx.index.search = args.search
    step_dtype = hcg.loss.neighbour_dtype
    print(f"HCG neighbours' forward passes in {step_dtype} (hcg.neighbour_dtype={args.neighbour_dtype}); "
          f"search={args.search}, ivf_nprobe={idx.index.ivf_nprobe}")

    # (3) rebuild time
    builds = []
    for _ in range(2):
        t0 = time.perf_counter()
        idx.rebuild(hcg.replay_buffer)
        builds.append(time.perf_counter() - t0)
    hcg.loss.invalidate_cache()
    hook.update_curriculum()  # fit the curriculum so the sampler runs its SIR path

    # (1) training step ratio at each batch size, interleaved
    rows = []
    trainers = {"her": her, "hcg": hcg, **blocks, **({"previous": prev} if prev is not None else {}),
                **({"other": other} if other is not None else {})}
    parts = None
    if args.parts:
        sampler, est = hcg.replay_buffer.sampler, hcg.loss.hcg_estimator
        parts = {"hcg": _PartTimer({
            "sampler": (sampler, "sample"), "SIR draw": (sampler, "curriculum_goals"),
            "p_he count": (sampler, "_count_hindsight"), "bound terms": (est, "bound_terms"),
            "query": (est.index, "query"), "neighbour values": (est, "neighbour_values"),
            "prefetch": (est, "prefetch")}),
            "her": _PartTimer({"sampler": (her.replay_buffer.sampler, "sample")})}
    for b in args.batch:
        times = {name: [] for name in trainers}
        for t in trainers.values():
            t.config.batch_size = b
            _time_cycle(t)  # warm-up
        for timer in (parts or {}).values():
            timer.reset()
            timer.on = True
        for r in range(repeats):
            for name in list(trainers) if r % 2 == 0 else list(trainers)[::-1]:
                times[name].append(_time_cycle(trainers[name]))
                if parts is not None and name in parts:
                    parts[name].steps += trainers[name].config.updates_per_cycle
        m = {name: statistics.median(v) for name, v in times.items()}
        if parts is not None:
            for timer in parts.values():
                timer.on = False
            ph, pr = parts["hcg"].per_step(), parts["her"].per_step()
            extra_ms = (m["hcg"] - m["her"]) * 1e3
            parts_row = (f"(1) parts of the HCG step, batch {b} [ms]", extra_ms, "info", True,
                         f"HCG - HER per step (medians); mean per step over the timed cycles: sampler "
                         f"{ph['sampler']:.2f} (HER's {pr['sampler']:.2f}; SIR draw {ph['SIR draw']:.2f}, p_he count "
                         f"{ph['p_he count']:.2f}), bound terms {ph['bound terms']:.2f}, prefetch "
                         f"{ph['prefetch']:.2f}; query {ph['query']:.2f} and neighbour values "
                         f"{ph['neighbour values']:.2f} in either")
        rows.append((f"(1) HCG step / HER step, batch {b}", m["hcg"] / m["her"], "<= 1.5", m["hcg"] / m["her"] <= 1.5,
                     f"HCG {m['hcg'] * 1e3:.1f} ms, HER {m['her'] * 1e3:.1f} ms per gradient step "
                     f"(median of {repeats} cycles of 40)"))
        if parts is not None:
            rows.append(parts_row)
        if blocks:
            r_block = m["hcg_block"] / m["her_block"]
            rows.append((f"(1) HCG step / HER step, batch {b}, sample_block", r_block, "<= 1.5", r_block <= 1.5,
                         f"HCG {m['hcg_block'] * 1e3:.1f} ms, HER {m['her_block'] * 1e3:.1f} ms per gradient step; "
                         f"block / per-step draws: HCG {m['hcg_block'] / m['hcg']:.3f}, "
                         f"HER {m['her_block'] / m['her']:.3f}"))
        if other is not None:
            rows.append((f"(1) HCG with {other_name} / HER, batch {b}", m["other"] / m["her"], "info", True,
                         f"{m['other'] * 1e3:.1f} ms per step; default HCG / this: {m['hcg'] / m['other']:.3f}"))
        if prev is not None:
            rows.append((f"(1) as before 17 Dec / HER, batch {b}", m["previous"] / m["her"], "info", True,
                         f"{m['previous'] * 1e3:.1f} ms per step; HCG now / before: {m['hcg'] / m['previous']:.3f}"))

    for timer in (parts or {}).values():
        timer.close()

    # (2) query latency (as the HCG step calls it, then gathering the payload) and recall@n
    # 5 query batches per repeat, the same ones for every row; the two calls alternate which goes
    # first (the second one finds the probed lists in the cache)
    queries = [hcg.replay_buffer.sample(256)["next"] for _ in range(5 * repeats)]
    lat, lat_gather, lat_ref, recalls = [], [], [], []
    same = 0
    for i, nxt in enumerate(queries):
        calls = ("step", "gather", "ref") if i % 2 == 0 else ("ref", "gather", "step")
        for call in calls:
            t0 = time.perf_counter()
            if call == "ref":  # features, then the search of before 17 Dec (same features as query's)
                ref = _topk_query(idx.index, *idx.td_features(nxt))
                lat_ref.append(time.perf_counter() - t0)
            else:
                got = idx.query(nxt, gather=call == "gather")
                (lat_gather if call == "gather" else lat).append(time.perf_counter() - t0)
                if call == "step":
                    approx = got
        same += int((approx["index"] == ref).all(-1).sum()) if args.search == "knn" else 0
        recalls.append(_recall(idx, nxt, approx))
    total = sum(n for _, n in recalls)
    nb_per_query = total / (256 * len(queries))
    # recall over all the queries (a median of per-batch recalls is noisy with few neighbours)
    recall = sum(h for h, _ in recalls) / total if total else float("nan")
    lat_ms = statistics.median(lat) * 1e3
    rows += [
        ("(2) query latency, batch 256 [ms]", lat_ms, "<= 5", lat_ms <= 5,
         f"as the HCG step calls it (gather=False), median of {len(lat)} (min {min(lat) * 1e3:.2f}); "
         f"index {idx.num_points} points, "
         f"{idx.index.index_type}, {nb_per_query:.2f} exact neighbours/query"),
        ("(2) recall@n vs exact Eq. 3", recall, ">= 0.9", recall >= 0.9,
         f"n = {idx.index.num_neighbours}, eps1 = {idx.index.radius}, search={args.search}, "
         f"over {len(queries)} x 256 queries"),
        ("(2) query + gather, batch 256 [ms]", statistics.median(lat_gather) * 1e3, "info", True,
         "gathering the neighbours' inputs and payload too"),
        ("(2) query / top-k search of before", statistics.median(lat) / statistics.median(lat_ref), "info", True,
         f"same queries, interleaved; the same neighbours in {same} of {256 * len(queries)} rows"
         if args.search == "knn" else "same queries, interleaved"),
    ]
    big = max(args.batch)
    if big != 256:
        lat_big, lat_big_ref = [], []
        for r in range(repeats):
            nxt = hcg.replay_buffer.sample(big)["next"]
            for call in ("step", "ref") if r % 2 == 0 else ("ref", "step"):
                t0 = time.perf_counter()
                if call == "step":
                    idx.query(nxt, gather=False)
                    lat_big.append(time.perf_counter() - t0)
                else:
                    _topk_query(idx.index, *idx.td_features(nxt))
                    lat_big_ref.append(time.perf_counter() - t0)
        m_big, m_big_ref = statistics.median(lat_big), statistics.median(lat_big_ref)
        rows.append((f"(2) query latency, batch {big} [ms]", m_big * 1e3, "info", True,
                     f"as the HCG step calls it (median of {repeats}); {m_big / m_big_ref:.2f} x the top-k "
                     f"search of before ({m_big_ref * 1e3:.1f} ms), interleaved"))
    # recall of the alternatives on the same kind of queries (search=range; ivf_nprobe 1)
    ni = idx.index
    alternatives = [("search=range", "range", None)]
    if ni.index_type == "ivf" and ni._search_index.nprobe != 1:
        alternatives.append(("ivf_nprobe=1", args.search, 1))
    for name, mode, nprobe in alternatives:
        saved = (ni.search, ni._search_index.nprobe if ni.index_type == "ivf" else None)
        ni.search = mode
        if nprobe is not None:
            ni._search_index.nprobe = nprobe
        alt_lat, alt_rec = [], []
        for nxt in queries:
            t0 = time.perf_counter()
            got = idx.query(nxt, gather=False)
            alt_lat.append(time.perf_counter() - t0)
            alt_rec.append(_recall(idx, nxt, got))
        ni.search = saved[0]
        if saved[1] is not None:
            ni._search_index.nprobe = saved[1]
        alt_recall = sum(h for h, _ in alt_rec) / total if total else float("nan")
        rows.append((f"(2) recall@n, {name}", alt_recall, "info", True,
                     f"query {statistics.median(alt_lat) * 1e3:.2f} ms (batch 256)"))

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

    rows += [
        ("(3) index rebuild [s]", statistics.median(builds), "info", True,
         f"K = {idx.index.num_clusters} k-means + IVF"),
        ("(4) bf16/fp32 time, neighbour forwards", timings["torch.bfloat16"] / timings["torch.float32"], "info", True,
         f"{len(ids)} points; max |bound diff| {bound_err:.4f}, max |Q diff| {q_err:.4f}"),
    ]
    print()
    for name, value, goal, ok, note in rows:
        flag = "" if goal == "info" else ("PASS" if ok else "FAIL")
        print(f"{name:40s} {value:9.3f}  goal {goal:7s} {flag:4s}  {note}")
    print(f"load average at the end: {_load()}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({r[0]: {"value": r[1], "goal": r[2], "note": r[4]} for r in rows}, indent=2)
        )


if __name__ == "__main__":
    main()
