"""Keeps HCG's neighbour index and curriculum current from a replay buffer (Algorithm 1's
per-episode and per-update steps), without a trainer."""
from __future__ import annotations

import logging
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_hcg.data.hcg_sampler import HCGSampler
from torchrl_hcg.data.replay_index import ReplayNeighbourIndex

logger = logging.getLogger(__name__)

P_VE_POINTS = ("all", "hindsight")


@runtime_checkable
class ValidityLoss(Protocol):
    """What :class:`HCGUpdater` needs of a loss (e.g. :class:`~torchrl_hcg.objectives.HCGDDPGLoss`).

    ``validity(points, exclude)`` is ``F > ε2`` (Eq. 4) of indexed augmented states with the
    target networks; ``invalidate_cache()`` drops values cached at indexed points.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import HCGSampler, NeighbourIndex, ReplayNeighbourIndex, make_episode_buffer
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> class FirstHalfValid:  # F > eps2 at the first half of the evaluated points
        ...     def __init__(self):
        ...         self.invalidations = 0
        ...     def validity(self, points, exclude=None):
        ...         return torch.arange(points.shape[0]) < points.shape[0] // 2
        ...     def invalidate_cache(self):
        ...         self.invalidations += 1
        >>> loss = FirstHalfValid()
        >>> isinstance(loss, ValidityLoss)
        True
        >>> index = ReplayNeighbourIndex(GoalNormalizer(4, 2), NeighbourIndex(num_clusters=4))
        >>> rb = make_episode_buffer(capacity=400, horizon=10, sampler=HCGSampler(index), batch_size=32)
        >>> hcg = HCGUpdater(rb, loss, curriculum_every=1, min_valid=1)
        >>> g = torch.Generator().manual_seed(0)
        >>> episodes = TensorDict({"observation": torch.randn(8, 10, 4, generator=g),
        ...     "achieved_goal": torch.rand(8, 10, 2, generator=g), "desired_goal": torch.rand(8, 10, 2, generator=g),
        ...     "action": torch.rand(8, 10, 2, generator=g),
        ...     "next": {"achieved_goal": torch.rand(8, 10, 2, generator=g)}}, [8, 10])
        >>> _ = rb.extend(episodes)
        >>> hcg.after_extend(episodes)  # builds the index and drops the loss's cache
        >>> _ = rb.sample()
        >>> hcg.after_update()  # drops the cache again, then fits the curriculum on the valid points
        >>> loss.invalidations, hcg.metrics()["hcg/index_points"], hcg.metrics()["hcg/valid_fraction"]
        (2, 160, 0.5)
    """

    def validity(self, points: TensorDictBase, exclude: torch.Tensor | None = None) -> torch.Tensor: ...

    def invalidate_cache(self) -> None: ...


class HCGUpdater:
    """Keeps the HCG index, the loss's neighbour-value cache and the curriculum in step with
    a replay buffer and its loss: Algorithm 1's bookkeeping as one small object.

    Call :meth:`after_extend` after each ``rb.extend(episodes)`` and :meth:`after_update`
    after each target-network update (e.g. ``SoftUpdate.step()``):

    * every ``rebuild_every`` stored episodes (and while the index is empty) the neighbour
      index and its K-means clusters are rebuilt from the buffer (Algorithm 1, "perform the
      K-means clustering in R"; lazily, as Section 3.3 allows) and the loss's cached
      neighbour values are dropped;
    * after each target update the cached values are dropped; every ``curriculum_every``
      target updates, F (Eq. 4) of ``validity_points`` indexed experiences is computed with
      the target networks, the valid ones (F > ε2) give ``p_ve`` and the curriculum (Eq. 8)
      is updated with the clusters of the hindsight experiences the sampler drew since the
      last update (``p_he``).

    The curriculum's diagnostics (``hcg/entropy_p_he``, ``hcg/entropy_p_skewed``, ...) and the
    index's size and build time are in :meth:`metrics`. The trainer's
    :class:`~torchrl_hcg.trainers.HCGHook` is a thin adapter over this class.

    Args:
        replay_buffer: the episode buffer whose storage the index is built from (``None``:
            bind one later with :meth:`bind`).
        loss: anything with ``validity``/``invalidate_cache`` (:class:`ValidityLoss`), e.g.
            :class:`~torchrl_hcg.objectives.HCGDDPGLoss`; ``None`` (no bound, no F): every
            evaluated indexed experience counts as valid for ``p_ve``.

    Keyword Args:
        index: the :class:`~torchrl_hcg.data.ReplayNeighbourIndex` (default: the sampler's,
            else the loss's ``index``).
        sampler: the :class:`~torchrl_hcg.data.HCGSampler` whose curriculum is updated
            (default: the buffer's sampler if it is one; ``None`` and no such sampler: the
            curriculum is not updated, e.g. the curriculum-free ablation).
        rebuild_every: stored episodes between index rebuilds.
        curriculum_every: target-network updates between curriculum updates.
        validity_points: indexed experiences whose F is evaluated per curriculum update.
        min_valid: with fewer valid experiences, all evaluated ones are used (early
            training, when few neighbourhoods are explored yet).
        p_ve_points: which indexed experiences ``p_ve`` counts: ``"all"`` (default, under
            original and hindsight goals) or ``"hindsight"`` (only those under hindsight
            goals, which the curriculum's draws from an episode's future can reach).
        generator: RNG of the per-update choice of evaluated experiences.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import (HCGSampler, HCGUpdater, NeighbourIndex, ReplayNeighbourIndex,
        ...     make_episode_buffer)
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> index = ReplayNeighbourIndex(GoalNormalizer(4, 2), NeighbourIndex(num_clusters=4))
        >>> rb = make_episode_buffer(capacity=400, horizon=10, sampler=HCGSampler(index), batch_size=32)
        >>> hcg = HCGUpdater(rb, rebuild_every=4, curriculum_every=2)
        >>> T = 10
        >>> episodes = TensorDict({"observation": torch.randn(8, T, 4), "achieved_goal": torch.rand(8, T, 2),
        ...     "desired_goal": torch.rand(8, T, 2), "action": torch.rand(8, T, 2),
        ...     "next": {"achieved_goal": torch.rand(8, T, 2)}}, [8, T])
        >>> _ = rb.extend(episodes)
        >>> hcg.after_extend(episodes)  # the index was empty: built now
        >>> _ = rb.sample()
        >>> hcg.after_update(); hcg.after_update()  # the 2nd target update refits the curriculum
        >>> rb.sampler.curriculum.is_fitted, sorted(hcg.metrics())[:2]
        (True, ['hcg/entropy_p_he', 'hcg/entropy_p_skewed'])
    """

    def __init__(
        self,
        replay_buffer: ReplayBuffer | None,
        loss: ValidityLoss | None = None,
        *,
        index: ReplayNeighbourIndex | None = None,
        sampler: HCGSampler | None = None,
        rebuild_every: int = 50,
        curriculum_every: int = 10,
        validity_points: int = 4096,
        min_valid: int = 256,
        p_ve_points: str = "all",
        generator: torch.Generator | None = None,
    ) -> None:
        for name, v in (
            ("rebuild_every", rebuild_every),
            ("curriculum_every", curriculum_every),
            ("validity_points", validity_points),
        ):
            if v <= 0:
                raise ValueError(f"hcg.{name} must be positive, got {v}.")
        if sampler is None and replay_buffer is not None and isinstance(replay_buffer.sampler, HCGSampler):
            sampler = replay_buffer.sampler
        if index is None:
            index = getattr(sampler, "index", None)
        if index is None:
            index = getattr(loss, "index", None)
        if index is None:
            raise ValueError("HCGUpdater needs an index: pass index=, an HCGSampler, or a loss with an .index.")
        if p_ve_points not in P_VE_POINTS:
            raise ValueError(f"hcg.p_ve_points must be one of {P_VE_POINTS}, got {p_ve_points!r}.")
        if p_ve_points == "hindsight" and index.hindsight_fraction == 0:
            raise ValueError("hcg.p_ve_points='hindsight' needs indexed hindsight points: hcg.hindsight_fraction is 0.")
        self.replay_buffer = replay_buffer
        self.index = index
        self.sampler = sampler
        self.loss = loss
        self.rebuild_every = int(rebuild_every)
        self.curriculum_every = int(curriculum_every)
        self.validity_points = int(validity_points)
        self.min_valid = int(min_valid)
        self.p_ve_points = p_ve_points
        self.generator = generator
        self.episodes_since = 0
        self.num_target_updates = 0
        self._stats: dict[str, float] = {}
        self._pending_index: dict[str, Any] | None = None  # a loaded index state, rebuilt once the buffer is bound

    def bind(self, replay_buffer: ReplayBuffer) -> None:
        """Sets the buffer the index is built from (for an updater created without one)."""
        self.replay_buffer = replay_buffer

    # ------------------------------------------------------------------ schedules
    def after_extend(self, episodes: int | TensorDictBase) -> None:
        """Counts newly stored episodes (a number, or the ``[n, T]`` batch just written) and
        rebuilds the index when ``rebuild_every`` have accumulated or the index is empty."""
        n = int(episodes) if isinstance(episodes, int) else int(episodes.shape[0])
        self._restore_index()
        self.episodes_since += n
        if self.index.is_empty or self.episodes_since >= self.rebuild_every:
            self.rebuild()

    def after_update(self) -> None:
        """Call after each target-network update: drops the loss's cached neighbour values and
        updates the curriculum every ``curriculum_every`` calls."""
        self.invalidate_cache()
        self.num_target_updates += 1
        if self.sampler is not None and self.num_target_updates % self.curriculum_every == 0:
            self.update_curriculum()

    # ------------------------------------------------------------------ steps
    def rebuild(self) -> None:
        """Rebuilds the neighbour index and its clusters from the buffer now (also after a
        reload: the index is derived data that is not checkpointed)."""
        if self.replay_buffer is None:
            raise RuntimeError("HCGUpdater has no replay buffer: pass one or call bind(replay_buffer) first.")
        self._pending_index = None  # a fresh build replaces a loaded one
        self.index.rebuild(self.replay_buffer)
        self.invalidate_cache()
        self.episodes_since = 0
        self._stats["hcg/index_points"] = self.index.num_points
        self._stats["hcg/index_build_s"] = self.index.last_build_s
        nn_index = getattr(self.index, "index", None)
        if getattr(nn_index, "measured_recall", None) is not None:  # hcg.ivf_recall_target chose the probes
            self._stats["hcg/ivf_nprobe"] = nn_index.nprobe
            self._stats["hcg/ivf_recall"] = nn_index.measured_recall

    def invalidate_cache(self) -> None:
        """Drops the loss's cached neighbour values, and nothing else: call it after a target
        update that :meth:`after_update` does not follow (several target steps between two
        calls of :meth:`after_update`, e.g. one every few gradient steps)."""
        if self.loss is not None:
            self.loss.invalidate_cache()

    @torch.no_grad()
    def update_curriculum(self) -> None:
        """One curriculum update (Eq. 8) from ``validity_points`` indexed experiences."""
        self._restore_index()
        if self.sampler is None or self.index.is_empty or self.index.index.payload is None:
            return
        m = self.index.num_points
        n = min(self.validity_points, m)
        pick = torch.randperm(m, generator=self.generator)[:n]
        points = self.index.index.payload[pick]
        eligible = self.index.is_hindsight[pick] if self.p_ve_points == "hindsight" else torch.ones(n, dtype=torch.bool)
        if self.loss is not None:
            valid = self.loss.validity(points, exclude=pick).cpu()  # on the learner's device; picks are cpu
            self._stats["hcg/valid_fraction"] = valid.float().mean().item()
            keep = valid & eligible
            if int(keep.sum()) < self.min_valid:
                keep = eligible
        else:
            keep = eligible
        clusters = self.index.index.cluster_of_points[pick][keep]
        stats = self.sampler.update_curriculum(points["goal_feature"][keep], clusters)
        self._stats.update(stats)

    # ------------------------------------------------------------------ reporting and state
    def metrics(self) -> dict[str, float]:
        """The index's size and build time, F's valid fraction and the curriculum's diagnostics."""
        return dict(self._stats)

    def state_dict(self) -> dict[str, Any]:
        """The schedules' counters, the draw generator and what rebuilds the index exactly
        (:meth:`ReplayNeighbourIndex.state_dict`: the rows its last build read, not the
        FAISS index itself)."""
        return {
            "episodes_since": self.episodes_since,
            "cycles": self.num_target_updates,
            "stats": self._stats,
            "generator": self.generator.get_state() if self.generator is not None else None,
            # a loaded index not rebuilt yet is saved as it was loaded
            "index": self._pending_index if self._pending_index is not None
            else self.index.state_dict() if hasattr(self.index, "state_dict") else None,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`. The index is rebuilt from the (restored) buffer's rows
        its last build read, at the next :meth:`after_extend` or :meth:`update_curriculum`
        (or at once if the buffer is bound), so a resumed run queries the index the
        uninterrupted run did. A state without it (older checkpoints) rebuilds the index
        from the whole buffer at the next extend instead."""
        self.num_target_updates = state["cycles"]
        self._stats = dict(state["stats"])
        if self.generator is not None and state.get("generator") is not None:
            self.generator.set_state(state["generator"])
        if state.get("index") is not None and state["index"].get("last_build"):
            self.episodes_since = int(state["episodes_since"])
            self._pending_index = state["index"]
        else:  # the index is derived data: rebuild it from the restored buffer at the next extend
            self.episodes_since = self.rebuild_every

    def _restore_index(self) -> bool:
        if self._pending_index is None or self.replay_buffer is None:
            return False
        state, self._pending_index = self._pending_index, None
        self.index.load_state_dict(state, self.replay_buffer)
        self.invalidate_cache()
        return True

    def restore_or_rebuild(self) -> None:
        """The index now: the one a loaded state describes (rebuilt from the rows its last
        build read, as a resume does), else a fresh build from the buffer."""
        if not self._restore_index():
            self.rebuild()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(rebuild_every={self.rebuild_every}, curriculum_every={self.curriculum_every}, "
            f"validity_points={self.validity_points}, p_ve_points={self.p_ve_points!r}, "
            f"curriculum={'on' if self.sampler is not None else 'off'}, loss={type(self.loss).__name__})"
        )
