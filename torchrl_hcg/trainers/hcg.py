"""The per-episode and per-cycle steps of Algorithm 1 as a trainer hook."""
from __future__ import annotations

import logging
from typing import Any

import torch

from torchrl_hcg.data.hcg_sampler import HCGSampler
from torchrl_hcg.data.replay_index import ReplayNeighbourIndex
from torchrl_hcg.objectives.hcg import HCGDDPGLoss

logger = logging.getLogger(__name__)

P_VE_POINTS = ("all", "hindsight")


class HCGHook:
    """Keeps the HCG index, value cache and curriculum in step with training.

    * ``after_extend`` (new episodes stored): rebuild the neighbour index and its
      K-means clusters every ``rebuild_every`` episodes (Algorithm 1, "perform the
      K-means clustering in R"; lazily, as Section 3.3 allows).
    * ``after_cycle`` (the target networks moved): invalidate the loss's cached neighbour
      values; every ``curriculum_every`` cycles, compute the likelihood F (Eq. 4) of
      ``validity_points`` indexed experiences with the target networks, keep the valid
      ones (F > ε2) and update the curriculum (Eq. 8) with the clusters of the hindsight
      experiences sampled since the last update.

    Args:
        index, sampler, loss: the HCG parts (``sampler`` or ``loss`` may be ``None`` for
            ablations that turn the curriculum or the bound off).

    Keyword Args:
        rebuild_every: episodes between index rebuilds.
        curriculum_every: cycles between curriculum updates.
        validity_points: indexed experiences whose F is evaluated per curriculum update.
        min_valid: with fewer valid experiences, all evaluated ones are used (early
            training, when few neighbourhoods are explored yet).
        p_ve_points: which indexed experiences ``p_ve`` counts: ``"all"`` (default, as
            the paper's buffer holds them: under original and hindsight goals) or
            ``"hindsight"`` (only those under hindsight goals, which the curriculum's
            draws from an episode's future can reach; see ``docs/method.md``).
    """

    def __init__(
        self,
        index: ReplayNeighbourIndex,
        sampler: HCGSampler | None,
        loss: HCGDDPGLoss,
        *,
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
        self.index = index
        self.sampler = sampler
        self.loss = loss
        self.rebuild_every = rebuild_every
        self.curriculum_every = curriculum_every
        self.validity_points = validity_points
        self.min_valid = min_valid
        if p_ve_points not in P_VE_POINTS:
            raise ValueError(f"hcg.p_ve_points must be one of {P_VE_POINTS}, got {p_ve_points!r}.")
        if p_ve_points == "hindsight" and index.hindsight_fraction == 0:
            raise ValueError("hcg.p_ve_points='hindsight' needs indexed hindsight points: hcg.hindsight_fraction is 0.")
        self.p_ve_points = p_ve_points
        self.generator = generator
        self._episodes_since = 0
        self._cycles = 0
        self._stats: dict[str, float] = {}

    def after_extend(self, trainer: Any, episodes) -> None:
        self._episodes_since += episodes.shape[0]
        if self.index.is_empty or self._episodes_since >= self.rebuild_every:
            self.rebuild(trainer)

    def rebuild(self, trainer: Any) -> None:
        """Rebuilds the neighbour index and its clusters from the trainer's buffer now
        (after a reload, the index is derived data that is not checkpointed)."""
        self.index.rebuild(trainer.replay_buffer)
        self.loss.invalidate_cache()
        self._episodes_since = 0
        self._stats["hcg/index_points"] = self.index.num_points
        self._stats["hcg/index_build_s"] = self.index.last_build_s

    def after_cycle(self, trainer: Any) -> None:
        self.loss.invalidate_cache()
        self._cycles += 1
        if self.sampler is not None and self._cycles % self.curriculum_every == 0:
            self.update_curriculum()

    @torch.no_grad()
    def update_curriculum(self) -> None:
        if self.index.is_empty or self.index.index.payload is None:
            return
        m = self.index.num_points
        n = min(self.validity_points, m)
        pick = torch.randperm(m, generator=self.generator)[:n]
        points = self.index.index.payload[pick]
        valid = self.loss.validity(points, exclude=pick)
        self._stats["hcg/valid_fraction"] = valid.float().mean().item()
        eligible = self.index.is_hindsight[pick] if self.p_ve_points == "hindsight" else torch.ones_like(valid)
        keep = valid & eligible
        if int(keep.sum()) < self.min_valid:
            keep = eligible
        clusters = self.index.index.cluster_of_points[pick][keep]
        stats = self.sampler.update_curriculum(points["goal_feature"][keep], clusters)
        self._stats.update(stats)

    def metrics(self) -> dict[str, float]:
        return dict(self._stats)

    def state_dict(self) -> dict[str, Any]:
        return {"episodes_since": self._episodes_since, "cycles": self._cycles, "stats": self._stats}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._episodes_since = state["episodes_since"]
        self._cycles = state["cycles"]
        self._stats = dict(state["stats"])
        # the index is derived data: rebuild it from the restored buffer at the next extend
        self._episodes_since = self.rebuild_every
