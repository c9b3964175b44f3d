"""FAISS-backed neighbour index over augmented states ``x = (s, g~)`` (Section 3.2).

HCG clusters the augmented states of the replay buffer with K-means and, for a
next augmented state ``(s_{t+1}, g~)``, looks up up to ``n`` stored experiences
``(s^i, g~^i, a^i)`` with ``d((s_{t+1}, g~), (s^i, g~^i)) < eps1`` where ``d`` is the
distance of Eq. 3, ``d = l * ||s - s'|| + ||g~ - g~'||``.

FAISS searches an L2 space, so each point is embedded as ``z = concat(l * s, g~)``.
With ``a = l * ||s - s'||`` and ``b = ||g~ - g~'||``, ``||z - z'|| = sqrt(a^2 + b^2)``
and ``sqrt(a^2 + b^2) <= a + b = d <= sqrt(2) * ||z - z'||``: every point within
``eps1`` of the query under Eq. 3 is also within ``eps1`` in the embedding, and
the embedded order approximates the Eq. 3 order. The index therefore asks FAISS
for ``candidate_factor * n`` embedded nearest candidates, reranks them by the
exact Eq. 3 distance (:func:`~torchrl_hcg.functional.augmented_distance`),
drops those with ``d >= eps1`` and keeps the ``n`` closest.

How the candidates are found (``search``): ``"knn"`` (default) is the rule above, the
``candidate_factor * n`` embedded nearest candidates. Every Eq. 3 neighbour lies within
``eps1`` in the embedding, so a candidate farther than that there is dropped before the
rerank, and on an IVF index the search first asks FAISS for the points within (slightly
more than) ``eps1`` of the query in the probed lists (a range search, cheaper than a
top-``k`` heap), and keeps each query's ``candidate_factor * n`` closest of them: a
query with at most that many has all its possible neighbours among them, and they are
exactly its top-``k`` candidates that can pass the rerank; a query with more has its
top-``k`` candidates among them, all within ``eps1``. The neighbours are the same either
way. ``"range"`` drops the cap: every point of the probed lists within ``eps1`` is
reranked (a flat index then returns exactly :meth:`NeighbourIndex.exact_query`'s
neighbours).

The caller passes already-normalised states and relative goals (for instance the
running mean/std normaliser outputs of DDPG+HER).

FAISS threads: this module never calls ``faiss.omp_set_num_threads``; FAISS uses
whatever the user (or OpenMP's defaults) set.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_hcg.data.neighbour_index import NeighbourIndex
    >>> g = torch.Generator().manual_seed(0)
    >>> states, goals = torch.randn(1000, 4, generator=g), torch.randn(1000, 2, generator=g)
    >>> payload = TensorDict({"action": torch.randn(1000, 3, generator=g)}, batch_size=[1000])
    >>> index = NeighbourIndex(num_clusters=8, num_neighbours=4, radius=2.0)
    >>> index.build(states, goals, payload)
    >>> td, cluster = index.query(states[:5], goals[:5], return_cluster=True)
    >>> td.batch_size, td["action"].shape, cluster.shape
    (torch.Size([5, 4]), torch.Size([5, 4, 3]), torch.Size([5]))
    >>> bool((td["index"][:, 0] == torch.arange(5)).all())  # each point is its own nearest
    True
"""
from __future__ import annotations

import logging
import math

import faiss
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from torchrl_hcg.functional import augmented_distance

__all__ = ["SEARCH_MODES", "NeighbourIndex"]

logger = logging.getLogger(__name__)

_RESERVED_KEYS = ("index", "distance", "mask", "state", "rel_goal")

#: ``search``: ``"knn"`` (the ``candidate_factor * n`` embedded nearest candidates, reranked)
#: or ``"range"`` (every point of the probed lists within ``eps1`` in the embedding, reranked)
SEARCH_MODES = ("knn", "range")
# the squared embedded radius FAISS is asked for, eps1^2 * (1 + _SLACK_REL) + _SLACK_NORM * (largest
# squared norms of the stored and query embeddings): far above float32 rounding of FAISS's distances
# (which may be computed as |x|^2 + |y|^2 - 2 x.y), so no Eq. 3 neighbour is ever cut by it
_SLACK_REL = 2e-3
_SLACK_NORM = 1e-5
# with search="knn" on IVF, the range search runs while at most this share of the last queries
# had more than candidate_factor * n points within eps1 (above it the range result grows with the
# density, and a top-k heap search is cheaper)
_SATURATED_SWITCH = 0.5


def _as_numpy_f32(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())


def _order_by_query_distance_id(qid: np.ndarray, d2: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``np.lexsort((ids, d2, qid))`` of a range search's result: by query, then distance, then id.

    One stable sort of an int64 key ``qid << 32 | bits(d2)`` does it (a float32 >= 0 orders as
    its bit pattern), where ``lexsort`` sorts three keys. Entries of equal query
    and distance keep their order, which is ascending id wherever they come from one IVF list
    (ids ascend within a list; duplicate points share a list); otherwise, or for a negative or
    ``-0.0`` distance, the ``lexsort`` itself is returned, so the result is always lexsort's.
    """
    if d2.size == 0 or np.signbit(d2).any() or (qid.size and int(qid.max()) >= 2**31):
        return np.lexsort((ids, d2, qid))
    key = (qid.astype(np.int64) << 32) | d2.astype(np.float32, copy=False).view(np.int32).astype(np.int64)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    tie = ks[1:] == ks[:-1]
    if tie.any():
        io = ids[order]
        if (io[1:][tie] < io[:-1][tie]).any():
            return np.lexsort((ids, d2, qid))
    return order


class NeighbourIndex:
    """K-means clusters and an ``eps1``-radius neighbour search over ``(s, g~)``.

    Args:
        state_weight: ``l`` of Eq. 3, the weight of the state distance (``>= 0``).
            Default ``1.0``: with normalised inputs, states and goals are on the same
            scale and the paper gives no other value.
        num_clusters: ``K``, the number of K-means clusters (clamped to the number
            of points at build time). Default ``64``.
        num_neighbours: ``n``, the number of neighbours returned per query.
            Default ``8``.
        radius: ``eps1`` of Section 3.2; only neighbours with ``d < radius`` are
            returned. Default ``1.0``: inputs are normalised to unit variance per
            feature, so ``d < 1`` means the whole augmented state moved by less than
            one standard deviation of a single feature (``l * ||ds|| + ||dg~||``
            summed), i.e. "small" relative to the typical spread (two random
            normalised 28-d augmented states are about ``sqrt(2 * 28) ~ 7.5`` apart),
            while consecutive steps of a trajectory usually fall inside it. Pass
            ``math.inf`` to disable the radius.
        candidate_factor: FAISS returns ``candidate_factor * num_neighbours``
            embedded-L2 candidates per query, reranked by the exact Eq. 3 distance.
            Default ``4``: the embedded order differs from the Eq. 3 order by at most a
            factor ``sqrt(2)``; ``benchmarks/hcg_overhead.py`` measures the resulting
            recall@n against :meth:`exact_query` on every run (0.96 to 1.0 on its
            trajectory-like FetchPush-sized data).
        flat_max_size: up to this many points an exact ``IndexFlatL2`` is used; above
            it an ``IndexIVFFlat``. Default ``4096``: a flat search costs O(M) per query,
            so above a few thousand points IVF is faster.
        ivf_nlist: number of IVF lists. ``None`` (default) uses ``round(sqrt(M))``,
            clamped so that every list has at least 39 training points (about 316 lists
            at M = 100k; the rebuild, k-means included, took about 1 s in the benchmark).
        ivf_nprobe: number of IVF lists visited per query. Default ``2``, the cheapest
            setting that kept recall@8 above 0.9 on the synthetic episodes of
            ``benchmarks/hcg_overhead.py`` (recall 0.985 there at M = 100k; ``1``: 0.93, with
            FAISS's share of the query halved). On a paper-scale FetchPush run's own buffer,
            where queries have far more neighbours, ``2`` gave 0.85 and ``4`` 0.97
            (``benchmarks/neighbour_recall.py --buffer-from RUN``, benchmarks/README.md).
        recall_target: ``None`` (default) keeps ``ivf_nprobe``. A float in ``(0, 1]``: after
            each IVF build the index measures its recall@n against :meth:`exact_query` on
            ``recall_queries`` of its own points (each query excluding itself; stored states
            are what next states look like) at ``ivf_nprobe`` probes and twice as many until
            the recall reaches the target or every list is probed, and keeps the first count
            that reaches it (:attr:`nprobe`, :attr:`measured_recall`). Deterministic for the
            same points and seed; the measurement costs one exact search of the queries and
            a few approximate ones a build.
        recall_queries: the number of stored points queried by ``recall_target``. Default ``256``.
        search: ``"knn"`` (default) or ``"range"``, see the module docstring. ``"knn"``
            returns the neighbours of the ``candidate_factor * n`` rule, whatever path the
            search takes; ``"range"`` may find more (recall against :meth:`exact_query` at
            least ``"knn"``'s) and needs a finite ``radius``; its result's size grows with
            the number of points within ``eps1`` of a query.
        kmeans_niter: K-means iterations. Default ``20``.
        max_train_points: K-means and IVF training use a random subsample of at most
            this many points. Default ``100_000``.
        seed: seed of the K-means initialisation and of the training subsamples;
            the same data and seed give the same clusters. Default ``0``.
        min_points: with fewer stored points than this the index is "empty": queries
            return no valid neighbour and :meth:`assign` returns ``-1``. Default ``1``.

    Attributes set by :meth:`build`: ``states`` ``[M, Ds]``, ``rel_goals`` ``[M, Dg]``,
    ``payload`` (TensorDict ``[M]`` or ``None``), ``centroids`` ``[K, Ds + Dg]`` in the
    embedded space, ``cluster_of_points`` ``LongTensor[M]`` (``-1`` when empty).

    Example:
        >>> import torch
        >>> index = NeighbourIndex(num_clusters=2, num_neighbours=2, radius=0.5)
        >>> s = torch.tensor([[0.0], [0.1], [5.0]])
        >>> g = torch.zeros(3, 1)
        >>> index.build(s, g)
        >>> td = index.query(torch.tensor([[0.05]]), torch.zeros(1, 1))
        >>> td["index"].tolist(), td["mask"].tolist()
        ([[0, 1]], [[True, True]])
    """

    def __init__(
        self,
        *,
        state_weight: float = 1.0,
        num_clusters: int = 64,
        num_neighbours: int = 8,
        radius: float = 1.0,
        candidate_factor: int = 4,
        flat_max_size: int = 4096,
        ivf_nlist: int | None = None,
        ivf_nprobe: int = 2,
        recall_target: float | None = None,
        recall_queries: int = 256,
        search: str = "knn",
        kmeans_niter: int = 20,
        max_train_points: int = 100_000,
        seed: int = 0,
        min_points: int = 1,
    ) -> None:
        if not (isinstance(state_weight, (int, float)) and state_weight >= 0 and math.isfinite(state_weight)):
            raise ValueError(f"state_weight must be a finite float >= 0, got {state_weight!r}.")
        if not (isinstance(radius, (int, float)) and radius > 0):
            raise ValueError(f"radius (eps1) must be a float > 0 (math.inf allowed), got {radius!r}.")
        for name, value, lo in (
            ("num_clusters", num_clusters, 1),
            ("num_neighbours", num_neighbours, 1),
            ("candidate_factor", candidate_factor, 1),
            ("flat_max_size", flat_max_size, 0),
            ("ivf_nprobe", ivf_nprobe, 1),
            ("recall_queries", recall_queries, 1),
            ("kmeans_niter", kmeans_niter, 1),
            ("max_train_points", max_train_points, 1),
            ("min_points", min_points, 1),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {value!r}.")
        if recall_target is not None and not (
            isinstance(recall_target, (int, float)) and not isinstance(recall_target, bool) and 0 < recall_target <= 1
        ):
            raise ValueError(f"recall_target must be None or a float in (0, 1], got {recall_target!r}.")
        if ivf_nlist is not None and (not isinstance(ivf_nlist, int) or ivf_nlist < 1):
            raise ValueError(f"ivf_nlist must be None or an int >= 1, got {ivf_nlist!r}.")
        self.state_weight = float(state_weight)
        self.requested_num_clusters = num_clusters
        self.num_neighbours = num_neighbours
        self.radius = float(radius)
        self.candidate_factor = candidate_factor
        self.flat_max_size = flat_max_size
        self.ivf_nlist = ivf_nlist
        self.ivf_nprobe = ivf_nprobe
        self.recall_target = None if recall_target is None else float(recall_target)
        self.recall_queries = recall_queries
        self.search = search
        self.kmeans_niter = kmeans_niter
        self.max_train_points = max_train_points
        self.seed = seed
        self.min_points = min_points

        self.states: Tensor | None = None
        self.rel_goals: Tensor | None = None
        self.payload: TensorDictBase | None = None
        self.centroids: Tensor | None = None
        self.cluster_of_points: Tensor | None = None
        self._search_index: faiss.Index | None = None
        self._centroid_index: faiss.Index | None = None
        self._quantizer: faiss.Index | None = None
        self._index_type: str | None = None
        self._max_sqnorm = 0.0  # largest squared norm of a stored embedding
        self._saturated_share = 0.0  # share of the last knn query's rows with > n_cand points within eps1
        self.measured_recall: float | None = None  # recall@n of the last build's recall_target measurement

    # ------------------------------------------------------------------ properties
    @property
    def search(self) -> str:
        """``"knn"`` or ``"range"`` (see the class arguments)."""
        return self._search

    @search.setter
    def search(self, mode: str) -> None:
        if mode not in SEARCH_MODES:
            raise ValueError(f"search must be one of {SEARCH_MODES}, got {mode!r}.")
        if mode == "range" and not math.isfinite(self.radius):
            raise ValueError("search='range' needs a finite radius (eps1); use search='knn' with radius=inf.")
        self._search = mode

    @property
    def num_points(self) -> int:
        """Number of points given to the last :meth:`build` (0 before any build)."""
        return 0 if self.states is None else self.states.shape[0]

    @property
    def num_clusters(self) -> int:
        """Effective number of K-means clusters (0 when the index is empty)."""
        return 0 if self.centroids is None else self.centroids.shape[0]

    @property
    def is_empty(self) -> bool:
        """Whether queries find no neighbours (not built, or fewer than ``min_points``)."""
        return self._search_index is None

    @property
    def index_type(self) -> str | None:
        """``"flat"``, ``"ivf"`` or ``None`` (empty)."""
        return self._index_type

    @property
    def nprobe(self) -> int | None:
        """The IVF lists a query probes (``ivf_nprobe``, or the count ``recall_target`` chose);
        ``None`` unless the index is IVF."""
        return int(self._search_index.nprobe) if self._index_type == "ivf" else None

    @property
    def state_dim(self) -> int | None:
        return None if self.states is None else self.states.shape[-1]

    @property
    def goal_dim(self) -> int | None:
        return None if self.rel_goals is None else self.rel_goals.shape[-1]

    # ------------------------------------------------------------------ helpers
    def _embed(self, states: Tensor, rel_goals: Tensor) -> Tensor:
        # zero columns up to a multiple of 8 leave L2 distances unchanged and let FAISS's
        # SIMD distance kernels run without a remainder loop (about 2x faster at d = 28)
        d = states.shape[-1] + rel_goals.shape[-1]
        pad = states.new_zeros(*states.shape[:-1], (-d) % 8)
        return torch.cat([self.state_weight * states, rel_goals, pad], dim=-1)

    def _check_inputs(self, states: Tensor, rel_goals: Tensor, *, building: bool) -> None:
        if not isinstance(states, Tensor) or not isinstance(rel_goals, Tensor):
            raise TypeError(
                f"states and rel_goals must be tensors, got {type(states).__name__} and "
                f"{type(rel_goals).__name__}."
            )
        if states.dim() != 2 or rel_goals.dim() != 2:
            raise ValueError(
                f"states must be [B, Ds] and rel_goals [B, Dg], got {tuple(states.shape)} "
                f"and {tuple(rel_goals.shape)}."
            )
        if states.shape[0] != rel_goals.shape[0]:
            raise ValueError(
                f"states and rel_goals must have the same number of rows, got "
                f"{states.shape[0]} and {rel_goals.shape[0]}."
            )
        if not building and self.states is not None and (
            states.shape[-1] != self.state_dim or rel_goals.shape[-1] != self.goal_dim
        ):
            raise ValueError(
                f"the index was built with Ds={self.state_dim}, Dg={self.goal_dim}; "
                f"got states {tuple(states.shape)} and rel_goals {tuple(rel_goals.shape)}."
            )

    def _subsample(self, m: int, generator: torch.Generator) -> Tensor | None:
        if m <= self.max_train_points:
            return None
        return torch.randperm(m, generator=generator)[: self.max_train_points]

    # ------------------------------------------------------------------ build
    def build(
        self,
        states: Tensor,
        rel_goals: Tensor,
        payload: TensorDictBase | None = None,
    ) -> None:
        """(Re)build the clusters and the search index from scratch.

        Args:
            states: ``[M, Ds]`` normalised states.
            rel_goals: ``[M, Dg]`` normalised relative goals.
            payload: optional TensorDict with ``batch_size [M]`` (e.g. ``observation``,
                ``desired_goal``, ``action``) gathered at the neighbours by
                :meth:`query`. Its keys must not be one of ``"index"``, ``"distance"``,
                ``"mask"``, ``"state"``, ``"rel_goal"``.

        ``M = 0`` (or ``M < min_points``) leaves an empty index. ``K`` is clamped to ``M``.
        """
        self._check_inputs(states, rel_goals, building=True)
        m = states.shape[0]
        if payload is not None:
            if not isinstance(payload, TensorDictBase):
                raise TypeError(f"payload must be a TensorDictBase or None, got {type(payload).__name__}.")
            if tuple(payload.batch_size) != (m,):
                raise ValueError(
                    f"payload must have batch_size [M]=[{m}], got {tuple(payload.batch_size)}."
                )
            clash = [k for k in _RESERVED_KEYS if k in payload.keys()]  # noqa: SIM118 (TensorDict: membership by keys())
            if clash:
                raise ValueError(f"payload keys {clash} clash with the keys reserved by query() {_RESERVED_KEYS}.")
        self.states = states.detach().to("cpu", torch.float32).contiguous()
        self.rel_goals = rel_goals.detach().to("cpu", torch.float32).contiguous()
        self.payload = payload
        self._search_index = None
        self._centroid_index = None
        self._quantizer = None
        self._index_type = None
        self.centroids = None
        if m < self.min_points or m == 0:
            self.cluster_of_points = torch.full((m,), -1, dtype=torch.long)
            logger.debug("NeighbourIndex: %d points < min_points=%d, index is empty.", m, self.min_points)
            return

        emb = self._embed(self.states, self.rel_goals)
        emb_np = _as_numpy_f32(emb)
        dim = emb_np.shape[1]
        self._max_sqnorm = float(np.square(emb_np, dtype=np.float64).sum(1).max())
        gen = torch.Generator().manual_seed(self.seed)

        # --- K-means (Section 3.2): centroids and the cluster of each point.
        k = min(self.requested_num_clusters, m)
        sub = self._subsample(m, gen)
        train_np = emb_np if sub is None else np.ascontiguousarray(emb_np[sub.numpy()])
        kmeans = faiss.Kmeans(
            dim,
            k,
            niter=self.kmeans_niter,
            seed=self.seed,
            verbose=False,
            min_points_per_centroid=1,
        )
        kmeans.train(train_np)
        centroids = np.ascontiguousarray(kmeans.centroids.astype(np.float32))
        self._centroid_index = faiss.IndexFlatL2(dim)
        self._centroid_index.add(centroids)
        _, assign = self._centroid_index.search(emb_np, 1)
        self.centroids = torch.from_numpy(centroids.copy())
        self.cluster_of_points = torch.from_numpy(assign[:, 0].astype(np.int64))

        # --- search index: exact flat up to flat_max_size, IVF above.
        if m <= self.flat_max_size:
            index = faiss.IndexFlatL2(dim)
            self._index_type = "flat"
        else:
            sub = self._subsample(m, gen)
            ivf_train = emb_np if sub is None else np.ascontiguousarray(emb_np[sub.numpy()])
            nlist = self.ivf_nlist if self.ivf_nlist is not None else int(round(math.sqrt(m)))
            nlist = max(1, min(nlist, ivf_train.shape[0] // 39))
            quantizer = faiss.IndexFlatL2(dim)
            index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_L2)
            index.cp.seed = self.seed
            index.train(ivf_train)
            index.nprobe = min(self.ivf_nprobe, nlist)
            # keep the quantizer alive as long as the IVF index
            self._quantizer = quantizer
            self._index_type = "ivf"
        index.add(emb_np)
        self._search_index = index
        self.measured_recall = None
        if self._index_type == "ivf" and self.recall_target is not None:
            self._tune_nprobe(emb_np)
        logger.debug(
            "NeighbourIndex built: %d points, %d clusters, %s search index.", m, k, self._index_type
        )

    def _tune_nprobe(self, emb_np: np.ndarray) -> None:
        """``recall_target``: the fewest probes (``ivf_nprobe``, doubled) reaching the target recall.

        The exact neighbours of the sampled points come from a flat FAISS range search over the
        embedded points (every Eq. 3 neighbour lies within ``eps1`` there), reranked by Eq. 3:
        the neighbours of :meth:`exact_query` (up to the order of equal distances), at the cost
        of one matrix product instead of ``exact_query``'s elementwise distances."""
        index, m = self._search_index, self.num_points
        gen = torch.Generator().manual_seed(self.seed + 1)
        q = torch.randperm(m, generator=gen)[: self.recall_queries]
        qs, qg = self.states[q], self.rel_goals[q]
        emb_q = np.ascontiguousarray(emb_np[q.numpy()])
        thresh = self._range_threshold(emb_q)
        if math.isfinite(thresh):
            flat = faiss.IndexFlatL2(emb_np.shape[1])
            flat.add(emb_np)
            lims, _, ids = flat.range_search(emb_q, thresh)
            del flat
            truth, _ = self._select_ragged(qs, qg, lims.astype(np.int64), torch.from_numpy(ids), q)
        else:  # no radius: the n nearest by Eq. 3
            truth = self.exact_query(qs, qg, exclude=q)["index"]
        total = int((truth >= 0).sum())
        saved = self._saturated_share
        nprobe = min(self.ivf_nprobe, index.nlist)
        while True:
            index.nprobe = nprobe
            self._saturated_share = 0.0
            idx, _ = self._search_neighbours(qs, qg, q)
            hits = ((idx.unsqueeze(-1) == truth.unsqueeze(-2)) & (truth >= 0).unsqueeze(-2)).any(-1).sum()
            recall = 1.0 if total == 0 else int(hits) / total
            if recall >= self.recall_target or nprobe >= index.nlist:
                break
            nprobe = min(2 * nprobe, index.nlist)
        self._saturated_share = saved
        self.measured_recall = recall
        logger.debug("NeighbourIndex: ivf nprobe %d of %d lists, recall@%d %.3f on %d of its points (target %.3f).",
                     nprobe, index.nlist, self.num_neighbours, recall, q.numel(), self.recall_target)

    # ------------------------------------------------------------------ assign
    def assign(self, states: Tensor, rel_goals: Tensor) -> Tensor:
        """Nearest K-means cluster of each query ("classifying a state to the nearest cluster").

        Args:
            states: ``[B, Ds]``; rel_goals: ``[B, Dg]``.

        Returns:
            ``LongTensor[B]`` cluster ids in ``[0, num_clusters)``, on the device of
            ``states``; all ``-1`` when the index is empty.
        """
        self._check_inputs(states, rel_goals, building=False)
        b = states.shape[0]
        if self._centroid_index is None or b == 0:
            return torch.full((b,), -1, dtype=torch.long, device=states.device)
        emb = self._embed(states.detach().to("cpu", torch.float32), rel_goals.detach().to("cpu", torch.float32))
        _, idx = self._centroid_index.search(_as_numpy_f32(emb), 1)
        return torch.from_numpy(idx[:, 0].astype(np.int64)).to(states.device)

    # ------------------------------------------------------------------ query
    def query(
        self,
        states: Tensor,
        rel_goals: Tensor,
        *,
        exclude: Tensor | None = None,
        return_cluster: bool = False,
        gather: bool = True,
    ) -> TensorDict | tuple[TensorDict, Tensor]:
        """Up to ``n`` neighbours of each query with Eq. 3 distance ``< radius``.

        Args:
            states: ``[B, Ds]`` normalised query states.
            rel_goals: ``[B, Dg]`` normalised query relative goals.
            exclude: optional ``LongTensor[B]``; the stored point with that index is
                never returned for that query (e.g. the query's own row). ``-1``
                excludes nothing.
            return_cluster: also return the nearest cluster of each query.
            gather: False returns only ``index``, ``distance`` and ``mask`` (callers that
                look neighbours up by index skip gathering their inputs and payload).

        Returns:
            A TensorDict with ``batch_size [B, n]``, sorted by increasing distance:

            - ``"index"``: int64 row in the built set, ``-1`` where invalid;
            - ``"distance"``: Eq. 3 distance, ``+inf`` where invalid;
            - ``"mask"``: bool, ``True`` for valid neighbours;
            - ``"state"`` ``[B, n, Ds]``, ``"rel_goal"`` ``[B, n, Dg]``: the neighbours'
              stored (normalised) inputs, zeros where invalid;
            - every payload key gathered at ``"index"``, zeros where invalid.

            With ``return_cluster=True``, ``(td, cluster)`` with ``cluster``
            ``LongTensor[B]`` as given by :meth:`assign`.

            Everything is on the device of ``states``.
        """
        self._check_inputs(states, rel_goals, building=False)
        device = states.device
        b, k_n = states.shape[0], self.num_neighbours
        q_states = states.detach().to("cpu", torch.float32)
        q_goals = rel_goals.detach().to("cpu", torch.float32)
        if self.is_empty or b == 0:
            idx = torch.full((b, k_n), -1, dtype=torch.long)
            dist = torch.full((b, k_n), math.inf)
        else:
            if exclude is not None:
                if exclude.shape != (b,):
                    raise ValueError(f"exclude must be a LongTensor[B]=[{b}], got {tuple(exclude.shape)}.")
                exclude = exclude.to("cpu", torch.long)
            idx, dist = self._search_neighbours(q_states, q_goals, exclude)
        if gather:
            td = self._make_output(idx, dist, q_states.shape[-1], q_goals.shape[-1], device)
        else:
            td = TensorDict({"index": idx, "distance": dist, "mask": idx >= 0}, batch_size=[b, k_n], device=device)
        if return_cluster:
            return td, self.assign(states, rel_goals)
        return td

    def exact_query(
        self,
        states: Tensor,
        rel_goals: Tensor,
        *,
        exclude: Tensor | None = None,
        chunk_size: int = 16_384,
    ) -> TensorDict:
        """Brute-force Eq. 3 neighbours over all stored points (for tests and benchmarks).

        Same arguments and output as :meth:`query` (without ``return_cluster``);
        the distance is computed in torch, over chunks of ``chunk_size`` stored points.

        Example:
            >>> import torch
            >>> index = NeighbourIndex(num_neighbours=2, radius=10.0)
            >>> index.build(torch.arange(4.0)[:, None], torch.zeros(4, 1))
            >>> index.exact_query(torch.tensor([[2.2]]), torch.zeros(1, 1))["index"].tolist()
            [[2, 3]]
        """
        self._check_inputs(states, rel_goals, building=False)
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}.")
        device = states.device
        b, k_n = states.shape[0], self.num_neighbours
        q_states = states.detach().to("cpu", torch.float32)
        q_goals = rel_goals.detach().to("cpu", torch.float32)
        best_idx = torch.full((b, k_n), -1, dtype=torch.long)
        best_dist = torch.full((b, k_n), math.inf)
        if not self.is_empty and b > 0:
            for start in range(0, self.num_points, chunk_size):
                stop = min(start + chunk_size, self.num_points)
                d = self.state_weight * torch.cdist(
                    q_states, self.states[start:stop], compute_mode="donot_use_mm_for_euclid_dist"
                ) + torch.cdist(q_goals, self.rel_goals[start:stop], compute_mode="donot_use_mm_for_euclid_dist")
                ids = torch.arange(start, stop).expand(b, -1)
                if exclude is not None:
                    d = d.masked_fill(ids == exclude.to("cpu").view(-1, 1), math.inf)
                d = d.masked_fill(~(d < self.radius), math.inf)
                all_d = torch.cat([best_dist, d], dim=1)
                all_i = torch.cat([best_idx, ids], dim=1)
                best_dist, pos = all_d.topk(k_n, dim=1, largest=False, sorted=True)
                best_idx = all_i.gather(1, pos)
            best_idx = best_idx.masked_fill(torch.isinf(best_dist), -1)
        return self._make_output(best_idx, best_dist, q_states.shape[-1], q_goals.shape[-1], device)

    def _range_threshold(self, emb: np.ndarray) -> float:
        """The squared embedded radius of the searches: ``eps1^2`` plus a slack above FAISS's
        float32 rounding (``inf`` for an infinite radius)."""
        if not math.isfinite(self.radius):
            return math.inf
        q_sqnorm = float(np.einsum("ij,ij->i", emb, emb).max())
        return self.radius**2 * (1.0 + _SLACK_REL) + _SLACK_NORM * (self._max_sqnorm + q_sqnorm)

    def _search_neighbours(self, q_states: Tensor, q_goals: Tensor, exclude: Tensor | None) -> tuple[Tensor, Tensor]:
        """``(idx, dist)`` ``[B, n]`` of a non-empty index (see the module docstring)."""
        b = q_states.shape[0]
        n_cand = min(self.num_points, self.candidate_factor * self.num_neighbours)
        emb = _as_numpy_f32(self._embed(q_states, q_goals))
        thresh = self._range_threshold(emb)
        index = self._search_index
        if self.search == "range":
            if thresh == math.inf:
                raise ValueError("search='range' needs a finite radius (eps1).")
            lims, _, ids = index.range_search(emb, thresh)
            return self._select_ragged(q_states, q_goals, lims.astype(np.int64), torch.from_numpy(ids), exclude)
        if self._index_type != "ivf" or thresh == math.inf or self._saturated_share > _SATURATED_SWITCH:
            d2, cand = index.search(emb, n_cand)
            if self._index_type == "ivf":
                self._saturated_share = float((d2[:, -1] < thresh).mean())
            rows, cols = np.nonzero((cand >= 0) & (d2 < thresh))
            dist = self._rerank(q_states, q_goals, cand.shape, rows, cols, cand[rows, cols], exclude)
            return self._select(torch.from_numpy(cand), dist)
        # IVF: the points within the threshold in the probed lists, each query's top n_cand of them
        # (a query with more has them all in the range result: no second scan of its lists)
        coarse_d, coarse_i = index.quantizer.search(emb, index.nprobe)
        lims, d2, ids = index.range_search_preassigned(emb, thresh, coarse_i, coarse_d)
        lims = lims.astype(np.int64)
        counts = np.diff(lims)
        self._saturated_share = float((counts > n_cand).mean())
        qid = np.repeat(np.arange(b), counts)
        # each query's points in the order of index.search's result (ascending distance, ties by
        # id): the candidate matrix is then the top-k one without its candidates beyond eps1,
        # and the selection breaks ties between equal distances (duplicate points) alike
        order = _order_by_query_distance_id(qid, d2, ids)
        ids = ids[order]
        rank = np.arange(ids.shape[0]) - lims[qid]
        top = rank < n_cand
        rows, cols, ids = qid[top], rank[top], ids[top]
        cand = np.full((b, n_cand), -1, dtype=np.int64)
        cand[rows, cols] = ids
        dist = self._rerank(q_states, q_goals, cand.shape, rows, cols, ids, exclude)
        return self._select(torch.from_numpy(cand), dist)

    def _pair_distances(self, q_states: Tensor, q_goals: Tensor, qid: Tensor, ids: Tensor) -> Tensor:
        """Eq. 3 distances of the pairs ``(query qid[j], stored point ids[j])``, ``+inf`` where
        ``>= radius`` (or NaN)."""
        dist = augmented_distance(q_states[qid], q_goals[qid], self.states[ids], self.rel_goals[ids], self.state_weight)
        return dist.masked_fill(~(dist < self.radius), math.inf)

    def _rerank(
        self, q_states: Tensor, q_goals: Tensor, shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray,
        ids: np.ndarray, exclude: Tensor | None,
    ) -> Tensor:
        """Eq. 3 distances ``[B, C]`` of the candidates ``ids`` at ``(rows, cols)`` of a candidate
        matrix of ``shape``; ``+inf`` elsewhere, at or beyond the radius and at ``exclude``."""
        rows, cols, ids = torch.from_numpy(rows), torch.from_numpy(cols), torch.from_numpy(ids)
        if exclude is not None:
            other = ids != exclude[rows]
            rows, cols, ids = rows[other], cols[other], ids[other]
        dist = torch.full(shape, math.inf)
        if rows.numel():
            dist[rows, cols] = self._pair_distances(q_states, q_goals, rows, ids)
        return dist

    def _select_ragged(
        self, q_states: Tensor, q_goals: Tensor, lims: np.ndarray, ids: Tensor, exclude: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """The ``n`` Eq. 3-closest of each query's range-search results (``lims``, ``ids``)."""
        b, k_n = q_states.shape[0], self.num_neighbours
        qid = torch.repeat_interleave(torch.arange(b), torch.from_numpy(np.diff(lims)))
        if exclude is not None:
            ok = ids != exclude[qid]
            qid, ids = qid[ok], ids[ok]
        dist = self._pair_distances(q_states, q_goals, qid, ids)
        ok = torch.isfinite(dist)
        qid, ids, dist = qid[ok], ids[ok], dist[ok]
        order = torch.argsort(dist, stable=True)
        order = order[torch.argsort(qid[order], stable=True)]  # by query, then by distance
        qid, ids, dist = qid[order], ids[order], dist[order]
        counts = torch.bincount(qid, minlength=b)
        rank = torch.arange(qid.shape[0]) - (torch.cumsum(counts, 0) - counts)[qid]
        top = rank < k_n
        idx = torch.full((b, k_n), -1, dtype=torch.long)
        out = torch.full((b, k_n), math.inf)
        idx[qid[top], rank[top]] = ids[top]
        out[qid[top], rank[top]] = dist[top]
        return idx, out

    def _select(self, cand: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
        k_n = self.num_neighbours
        n_keep = min(k_n, cand.shape[1])
        dist, pos = dist.topk(n_keep, dim=1, largest=False, sorted=True)
        idx = cand.gather(1, pos).masked_fill(torch.isinf(dist), -1)
        if n_keep < k_n:
            pad = k_n - n_keep
            idx = torch.cat([idx, idx.new_full((idx.shape[0], pad), -1)], dim=1)
            dist = torch.cat([dist, dist.new_full((dist.shape[0], pad), math.inf)], dim=1)
        return idx, dist

    def _make_output(self, idx: Tensor, dist: Tensor, ds: int, dg: int, device: torch.device) -> TensorDict:
        b, k_n = idx.shape
        mask = idx >= 0
        rows = idx[mask]  # the stored rows of the valid slots, in row-major slot order

        def spread(x: Tensor) -> Tensor:
            """``x[idx]`` ``[B, n, ...]`` with zeros at the invalid slots (gathers the valid rows only)."""
            out = torch.zeros((b, k_n, *x.shape[1:]), dtype=x.dtype, device=x.device)
            out[mask.to(x.device)] = x[rows.to(x.device)]
            return out

        if self.num_points > 0:
            nb_state, nb_goal = spread(self.states), spread(self.rel_goals)
        else:
            nb_state = torch.zeros(b, k_n, ds)
            nb_goal = torch.zeros(b, k_n, dg)
        td = TensorDict(
            {"index": idx, "distance": dist, "mask": mask, "state": nb_state, "rel_goal": nb_goal},
            batch_size=[b, k_n], device=device,
        )
        payload = self.payload
        if payload is not None:
            if payload.batch_size[0] == 0:  # nothing to gather from: zeros of the right shape and dtype
                gathered = payload.apply(
                    lambda x: torch.zeros((b, k_n, *x.shape[1:]), dtype=x.dtype, device=device), batch_size=[b, k_n]
                )
            else:
                gathered = payload.apply(spread, batch_size=[b, k_n])
            td.update(gathered if gathered.device == device else gathered.to(device))
        return td

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_points={self.num_points}, num_clusters={self.num_clusters}, "
            f"index_type={self.index_type}, state_weight={self.state_weight}, "
            f"num_neighbours={self.num_neighbours}, radius={self.radius})"
        )
