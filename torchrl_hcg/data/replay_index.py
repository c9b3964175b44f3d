"""The HCG neighbour index over an episode replay buffer (Section 3.2, Algorithm 1)."""
from __future__ import annotations

import copy
import hashlib
import logging
import threading
import time
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from torchrl_hcg.data.her import HERSampler, _episode_shape, read_storage
from torchrl_hcg.data.neighbour_index import NeighbourIndex
from torchrl_hcg.functional import GOAL_SPACES, goal_feature

logger = logging.getLogger(__name__)

#: the default payload keys (the storage keys of s_t, g, g_s and a_t); see ``*_key`` arguments
PAYLOAD_KEYS = ("observation", "desired_goal", "achieved_goal", "action")


@runtime_checkable
class GoalFeatureNormalizer(Protocol):
    """What the index needs of a normaliser (e.g. :class:`~torchrl_hcg.modules.GoalNormalizer`):
    ``obs``, ``goal`` and ``rel_goal`` map raw tensors to normalised ones; ``obs_dim`` and
    ``goal_dim`` are their widths.

    Examples:
        >>> import torch
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> isinstance(GoalNormalizer(obs_dim=3, goal_dim=2), GoalFeatureNormalizer)
        True
        >>> class Scale:  # any object with these five members will do
        ...     obs_dim, goal_dim = 3, 2
        ...     def obs(self, x):
        ...         return x / 10
        ...     def goal(self, x):
        ...         return x
        ...     def rel_goal(self, x):
        ...         return 2 * x
        >>> isinstance(Scale(), GoalFeatureNormalizer)
        True
        >>> index = ReplayNeighbourIndex(Scale())  # the index's search features are the normaliser's outputs
        >>> index.features(torch.full((1, 3), 10.0), torch.tensor([[1.0, 2.0]]), torch.tensor([[0.5, 0.5]]))
        (tensor([[1., 1., 1.]]), tensor([[1., 3.]]))
    """

    obs_dim: int
    goal_dim: int

    def obs(self, x: torch.Tensor) -> torch.Tensor: ...

    def goal(self, x: torch.Tensor) -> torch.Tensor: ...

    def rel_goal(self, x: torch.Tensor) -> torch.Tensor: ...


class ReplayNeighbourIndex:
    """Builds a :class:`~torchrl_hcg.data.NeighbourIndex` from the transitions of an episode buffer.

    The indexed set (Algorithm 1 stores both) holds ``max_points`` augmented states
    ``(s_t, g̃)`` of uniformly drawn stored transitions: a fraction ``1 - hindsight_fraction``
    under their original goal and the rest under a hindsight goal drawn at build time
    (HER ``future``: ``ag_{t'+1}``, ``t'`` uniform in ``[t, T-1]``). With
    ``max_points=None`` (or ``"all"``) it holds the whole buffer instead: each of the ``N``
    stored transitions once under its original goal, plus ``round(N·h/(1-h))`` hindsight
    points for ``h = hindsight_fraction < 1`` (each transition ``⌊h/(1-h)⌋`` times, the
    remainder a random subset without repeats), so the hindsight share stays ``h`` and
    ``M = N/(1-h)`` (``2N`` at the default 0.5: every transition twice, as Algorithm 1
    stores it); ``h = 1`` indexes each transition once under a hindsight goal (``M = N``).
    Features are the
    *normalised* observation and relative goal (``goal_space="relative"``, Section 3.1)
    or absolute goal (``"absolute"``, the ablation), computed with the current
    normaliser statistics. Each point keeps the raw ``observation``, ``desired_goal``,
    ``achieved_goal`` and executed ``action`` so the critic can be evaluated there, and
    the raw goal feature (``goal_feature``) for the curriculum.

    Queries normalise with the statistics of the moment; they drift slowly, and the
    index is rebuilt every few episodes (see :class:`~torchrl_hcg.data.HCGUpdater`).
    A query's relative goal is read from ``relative_goal_key`` when the queried tensordict
    holds it (as :class:`~torchrl_hcg.data.RelativeGoal` writes it after relabelling, at the
    root and under ``"next"``) and computed from its goals otherwise.

    Builds and queries hold one lock, so a query from another thread (a
    ``TensorDictReplayBuffer(prefetch=N)`` worker running :class:`~torchrl_hcg.data.NeighbourQuery`)
    never sees a half-built index. :meth:`stamped_query` records which build and which
    normaliser statistics a result came from, and :meth:`is_current` says whether it still
    holds: a result computed ahead of its use (a prefetched batch, a cycle's block of
    batches) is used only then.

    Args:
        normalizer: the networks' shared normaliser (:class:`GoalFeatureNormalizer`, e.g.
            :class:`~torchrl_hcg.modules.GoalNormalizer`).
        index: the FAISS index (its ``state_weight``, ``num_clusters``, ``num_neighbours``
            and ``radius`` are the paper's ``l``, ``K``, ``n`` and ``ε1``).

    Keyword Args:
        max_points: indexed points per build (at most twice the stored transitions);
            ``None`` or ``"all"``: the whole buffer, see above.
        hindsight_fraction: share of indexed points under hindsight goals.
        goal_space: ``"relative"`` (g̃ = g - g_s) or ``"absolute"`` (g).
        min_episodes: below this many stored episodes the index stays empty.
        achieved_goal_key: the post-step achieved goal ``ag_{t+1}`` hindsight goals are read from.
        observation_key, desired_goal_key, state_goal_key, action_key: the stored ``s_t``,
            ``g``, ``g_s`` (the achieved goal of ``s_t``) and ``a_t``; the payload keeps them
            under the same keys, and queries read the first three from the queried tensordict.
        relative_goal_key: the relative goal a query reads when present.
        generator: RNG of the build-time draws.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import NeighbourIndex, make_episode_buffer
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> rb = make_episode_buffer(capacity=200, horizon=10)
        >>> T = 10
        >>> ep = TensorDict({"observation": torch.randn(4, T, 3), "desired_goal": torch.zeros(4, T, 2),
        ...     "achieved_goal": torch.randn(4, T, 2), "action": torch.zeros(4, T, 2),
        ...     "next": {"achieved_goal": torch.randn(4, T, 2)}}, [4, T])
        >>> _ = rb.extend(ep)
        >>> idx = ReplayNeighbourIndex(GoalNormalizer(3, 2), NeighbourIndex(num_clusters=4, radius=10.0))
        >>> idx.rebuild(rb)
        >>> idx.num_points, idx.query(ep[0]).shape
        (80, torch.Size([10, 8]))
    """

    def __init__(
        self,
        normalizer: GoalFeatureNormalizer,
        index: NeighbourIndex | None = None,
        *,
        max_points: int | str | None = 100_000,
        hindsight_fraction: float = 0.5,
        goal_space: str = "relative",
        min_episodes: int = 1,
        achieved_goal_key: NestedKey = ("next", "achieved_goal"),
        observation_key: NestedKey = "observation",
        desired_goal_key: NestedKey = "desired_goal",
        state_goal_key: NestedKey = "achieved_goal",
        action_key: NestedKey = "action",
        relative_goal_key: NestedKey = "relative_goal",
        generator: torch.Generator | None = None,
    ) -> None:
        if goal_space not in GOAL_SPACES:
            raise ValueError(f"goal_space must be one of {GOAL_SPACES}, got {goal_space!r}.")
        if not 0.0 <= hindsight_fraction <= 1.0:
            raise ValueError(f"hindsight_fraction must be in [0, 1], got {hindsight_fraction}.")
        if max_points == "all":
            max_points = None
        if max_points is not None and (
            not isinstance(max_points, int) or isinstance(max_points, bool) or max_points <= 0
        ):
            raise ValueError(f"max_points must be a positive int, None or 'all', got {max_points!r}.")
        self.normalizer = normalizer
        self.index = index if index is not None else NeighbourIndex()
        self.max_points = None if max_points is None else int(max_points)
        self.hindsight_fraction = float(hindsight_fraction)
        self.goal_space = goal_space
        self.min_episodes = int(min_episodes)
        self.achieved_goal_key = achieved_goal_key
        self.observation_key = observation_key
        self.desired_goal_key = desired_goal_key
        self.state_goal_key = state_goal_key
        self.action_key = action_key
        self.relative_goal_key = relative_goal_key
        self.generator = generator
        self.version = 0
        self.last_build_s = 0.0
        self.is_hindsight = torch.zeros(0, dtype=torch.bool)
        self._last_build: dict[str, Any] | None = None  # what the last build read: rows, goal rows, normaliser
        self._lock = threading.RLock()  # builds against queries from other threads (prefetch)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_lock", None)  # a lock neither pickles nor deep-copies
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ features
    @property
    def payload_keys(self) -> tuple[NestedKey, ...]:
        """The stored keys each indexed point keeps (besides ``goal_feature``)."""
        return (self.observation_key, self.desired_goal_key, self.state_goal_key, self.action_key)

    def goal_feature(self, desired_goal: torch.Tensor, achieved_goal: torch.Tensor) -> torch.Tensor:
        """The raw goal coordinate of an augmented state: g̃ = g - g_s, or g
        (:func:`torchrl_hcg.functional.goal_feature`)."""
        return goal_feature(desired_goal, achieved_goal, self.goal_space)

    @torch.no_grad()
    def features(
        self,
        observation: torch.Tensor,
        desired_goal: torch.Tensor,
        achieved_goal: torch.Tensor | None,
        relative_goal: torch.Tensor | None = None,
        *,
        normalizer: GoalFeatureNormalizer | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised ``(s, g̃)`` (or ``(s, g)``) search features; a given ``relative_goal``
        is used instead of ``desired_goal - achieved_goal`` (``normalizer``: another one than
        the index's, e.g. its statistics at an earlier build)."""
        norm = self.normalizer if normalizer is None else normalizer
        s = norm.obs(observation)
        if self.goal_space == "relative":
            if relative_goal is None:
                relative_goal = self.goal_feature(desired_goal, achieved_goal)
            g = norm.rel_goal(relative_goal)
        else:
            g = norm.goal(desired_goal)
        return s, g

    def td_features(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`features` of the augmented states in ``td`` (read with the index's keys)."""
        rel = td.get(self.relative_goal_key, None) if self.goal_space == "relative" else None
        achieved = td.get(self.state_goal_key) if rel is None else None
        return self.features(td.get(self.observation_key), td.get(self.desired_goal_key), achieved, rel)

    # ------------------------------------------------------------------ build
    @property
    def num_points(self) -> int:
        return self.index.num_points

    @property
    def is_empty(self) -> bool:
        return self.index.is_empty

    @torch.no_grad()
    def rebuild(self, replay_buffer: TensorDictReplayBuffer) -> None:
        """Redraws the indexed set from ``replay_buffer`` and rebuilds clusters and search index."""
        with self._lock:
            self._rebuild(replay_buffer)

    def _rebuild(self, replay_buffer: TensorDictReplayBuffer) -> None:
        t0 = time.perf_counter()
        storage = replay_buffer.storage
        if len(storage) == 0:
            self.index.build(torch.zeros(0, self.normalizer.obs_dim), torch.zeros(0, self.normalizer.goal_dim))
            self.is_hindsight = torch.zeros(0, dtype=torch.bool)
            self.version += 1
            return
        n_eps, T = _episode_shape(storage)
        if n_eps < self.min_episodes:
            return
        # the same uniform transitions and HER-future goal times as the replay sampler
        draws = HERSampler("future", achieved_goal_key=self.achieved_goal_key, generator=self.generator)
        if self.max_points is None:
            ep, t, n_her = self._whole_buffer(n_eps, T)
            m = ep.shape[0]
        else:
            m = min(self.max_points, n_eps * T * 2)
            ep, t = draws.draw_transitions(n_eps, T, m)
            n_her = int(round(m * self.hindsight_fraction))
        goal_ep, goal_t = draws.draw_goal_times(ep[:n_her], t[:n_her], n_eps, T) if n_her else (ep[:0], t[:0])
        self._last_build = {
            "ep": ep.to(torch.int32), "t": t.to(torch.int32),
            "goal_ep": goal_ep.to(torch.int32), "goal_t": goal_t.to(torch.int32),
            "normalizer": {k: v.detach().clone() for k, v in self.normalizer.state_dict().items()},
        }
        self._build_from(storage, ep, t, goal_ep, goal_t)
        self.version += 1
        self.last_build_s = time.perf_counter() - t0
        logger.debug("HCG index rebuilt: %d points, %d clusters, %.2fs", m, self.index.num_clusters, self.last_build_s)

    def _build_from(self, storage: Any, ep: torch.Tensor, t: torch.Tensor, goal_ep: torch.Tensor,
                    goal_t: torch.Tensor, normalizer: GoalFeatureNormalizer | None = None) -> None:
        """Builds the index from the stored rows ``(ep, t)``, the first ``len(goal_ep)`` of
        them under the hindsight goals read at ``(goal_ep, goal_t)``."""
        ep, t, goal_ep, goal_t = (x.long() for x in (ep, t, goal_ep, goal_t))
        m, n_her = ep.shape[0], goal_ep.shape[0]
        data = TensorDict({k: read_storage(storage, k, (ep, t)) for k in self.payload_keys}, [m])
        if n_her:
            data.get(self.desired_goal_key)[:n_her] = read_storage(storage, self.achieved_goal_key, (goal_ep, goal_t))
        desired, achieved = data.get(self.desired_goal_key), data.get(self.state_goal_key)
        data.set("goal_feature", self.goal_feature(desired, achieved))
        s, gf = self.features(data.get(self.observation_key), desired, achieved, normalizer=normalizer)
        self.index.build(s, gf, data)
        self.is_hindsight = torch.arange(m) < n_her

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """What rebuilds this index exactly (:meth:`load_state_dict`): the stored rows and
        hindsight-goal rows its last build read and the normaliser's statistics then (not
        the built FAISS index, which is derived from them deterministically), its
        generator's state, its version. Tensors and numbers only."""
        with self._lock:
            return self._state_dict()

    def _state_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "generator": self.generator.get_state() if self.generator is not None else None,
            "last_build": self._last_build,
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any], replay_buffer: TensorDictReplayBuffer) -> None:
        """Restores :meth:`state_dict`, rebuilding the index from ``replay_buffer``'s rows as
        the last build read them (the same index, provided those rows were not overwritten
        since: a buffer that wrapped around gives the index of the rows it now holds)."""
        with self._lock:
            self._load_state_dict(state, replay_buffer)

    def _load_state_dict(self, state: dict[str, Any], replay_buffer: TensorDictReplayBuffer) -> None:
        if self.generator is not None and state.get("generator") is not None:
            self.generator.set_state(state["generator"])
        self.version = int(state.get("version", 0))
        build = state.get("last_build")
        if not build:
            return
        normalizer = copy.deepcopy(self.normalizer)
        normalizer.load_state_dict(build["normalizer"])
        self._last_build = build
        self._build_from(replay_buffer.storage, build["ep"], build["t"], build["goal_ep"], build["goal_t"], normalizer)

    def _whole_buffer(self, n_eps: int, T: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        """``(ep, t, n_her)`` of the ``max_points=None`` set: ``n_her`` hindsight points first
        (every transition ``n_her // N`` times, then a random subset of ``n_her % N`` without
        repeats), then every stored transition once under its original goal (none if ``h = 1``)."""
        n = n_eps * T
        h = self.hindsight_fraction
        n_her = n if h >= 1.0 else int(round(n * h / (1.0 - h)))
        flat = torch.arange(n)
        parts = [flat] * (n_her // n)
        if n_her % n:
            parts.append(torch.randperm(n, generator=self.generator)[: n_her % n])
        if h < 1.0:
            parts.append(flat)
        flat = torch.cat(parts) if parts else flat[:0]
        return flat // T, flat % T, n_her

    # ------------------------------------------------------------------ queries
    def query(self, td: TensorDictBase, *, exclude: torch.Tensor | None = None, gather: bool = True) -> TensorDict:
        """Neighbours ``[B, n]`` of the augmented states in ``td`` (raw ``observation_key``,
        ``desired_goal_key`` and ``state_goal_key``, or ``relative_goal_key`` when present);
        ``gather=False`` returns only their ``index``, ``distance`` and ``mask``."""
        with self._lock:
            s, g = self.td_features(td)
            return self.index.query(s, g, exclude=exclude, gather=gather)

    def stats_stamp(self) -> int:
        """A hash (int64) of the normaliser's statistics (all its buffers), which the search
        features depend on; ``0`` for a normaliser that is not a module (taken as fixed)."""
        buffers = getattr(self.normalizer, "named_buffers", None)
        if buffers is None:
            return 0
        digest = hashlib.blake2b(digest_size=8)
        for name, b in sorted(buffers(), key=lambda nb: nb[0]):
            digest.update(name.encode())
            digest.update(b.detach().cpu().contiguous().numpy().tobytes())
        return int.from_bytes(digest.digest(), "little", signed=True)

    @torch.no_grad()
    def stamped_query(self, td: TensorDictBase) -> TensorDict:
        """:meth:`query` (``gather=False``) of the augmented states ``td`` ``[B]`` as a
        tensordict of batch size ``[B]``: ``index``, ``distance``, ``mask`` ``[B, n]`` and the
        ``version`` and ``stats`` (:meth:`stats_stamp`) ``[B]`` (int64) of the build and the
        normaliser statistics it used, which :meth:`is_current` checks. Statistics that
        changed during the search (an update in another thread) give ``version`` ``-1``:
        never current. An empty index gives no neighbours (``mask`` all ``False``)."""
        with self._lock:
            b = td.batch_size
            before = self.stats_stamp()
            nb = self.query(td, gather=False)  # an empty index gives no neighbours
            after = self.stats_stamp()
            device = nb["index"].device
            return TensorDict({
                "index": nb["index"], "distance": nb["distance"], "mask": nb["mask"],
                "version": torch.full(b, self.version if before == after else -1, dtype=torch.int64, device=device),
                "stats": torch.full(b, after, dtype=torch.int64, device=device),
            }, batch_size=b)

    def is_current(self, result: TensorDictBase) -> bool:
        """Whether a :meth:`stamped_query` result still equals a fresh query: made with this
        index's current build and normaliser statistics, with ``n`` neighbours a row."""
        with self._lock:
            version, stats = result.get("version", None), result.get("stats", None)
            if version is None or stats is None or result.get("index").shape[-1] != self.index.num_neighbours:
                return False
            return bool((version == self.version).all()) and bool((stats == self.stats_stamp()).all())

    def assign(self, td: TensorDictBase) -> torch.Tensor:
        """Nearest k-means cluster of each augmented state in ``td`` (``-1`` if the index is empty)."""
        with self._lock:
            s, g = self.td_features(td)
            return self.index.assign(s, g)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(points={self.num_points}, goal_space={self.goal_space!r}, "
            f"max_points={self.max_points if self.max_points is not None else 'all'}, index={self.index!r})"
        )
