"""The HCG curriculum sampler (Section 3.3): hindsight goals drawn toward the cluster-skewed GMM."""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from torchrl_hcg.data.curriculum import ClusterSkewedGMM
from torchrl_hcg.data.her import HERSampler, _episode_shape, read_storage
from torchrl_hcg.data.replay_index import ReplayNeighbourIndex

logger = logging.getLogger(__name__)


class HCGSampler(HERSampler):
    """A drop-in replacement for :class:`~torchrl_hcg.data.HERSampler` whose hindsight goals
    follow the curriculum ``p_i`` of Eq. 8.

    Transitions and the relabelling mask are drawn exactly as HER does. For each
    relabelled transition ``(e, t)`` the sampler draws ``num_candidates`` HER-``future``
    goals of the same episode and keeps one by sampling-importance-resampling toward
    the GMM ``p_i`` of the candidates' goal features (relative goal ``g_c - ag_t`` by
    default), see :meth:`log_weights`. Goals therefore never leave the episode's future
    achieved goals, and the draw follows the curriculum, which α < 0 moves toward the
    clusters under-represented so far. Before the first curriculum update
    (:meth:`update_curriculum`) it is plain HER ``future``.

    The clusters of the relabelled experiences it draws are counted (``p_he`` of
    Section 3.3); :meth:`update_curriculum` consumes them with the valid experiences.

    Args:
        index: the :class:`~torchrl_hcg.data.ReplayNeighbourIndex` (its clusters).
        replay_k: as for HER.

    Keyword Args:
        num_candidates: SIR candidates per relabelled transition (1 = HER future).
        curriculum: the :class:`~torchrl_hcg.data.ClusterSkewedGMM` (α lives there).
        use_curriculum: False turns the curriculum off (ablation): plain HER future goals.
        weighting: SIR weights, ``"ratio"`` (toward ``p_i``, default) or ``"density"``
            (``∝ p_i``), see :meth:`log_weights`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import Compose
        >>> from torchrl_hcg.data import (HCGSampler, HERRelabel, NeighbourIndex, RelativeGoal,
        ...     ReplayNeighbourIndex, make_episode_buffer)
        >>> from torchrl_hcg.envs import PointMassReward
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> index = ReplayNeighbourIndex(GoalNormalizer(4, 2), NeighbourIndex(num_clusters=4))
        >>> sampler = HCGSampler(index)
        >>> rb = make_episode_buffer(capacity=400, horizon=10, sampler=sampler, batch_size=32,
        ...     transform=Compose(HERRelabel(PointMassReward(0.1), sampler=sampler), RelativeGoal()))
        >>> T = 10
        >>> _ = rb.extend(TensorDict({"observation": torch.randn(8, T, 4), "achieved_goal": torch.rand(8, T, 2),
        ...     "desired_goal": torch.rand(8, T, 2), "action": torch.rand(8, T, 2), "next": {
        ...     "achieved_goal": torch.rand(8, T, 2), "desired_goal": torch.rand(8, T, 2),
        ...     "reward": -torch.ones(8, T, 1), "done": torch.zeros(8, T, 1, dtype=torch.bool)}}, [8, T]))
        >>> index.rebuild(rb)
        >>> _ = rb.sample()
        >>> stats = sampler.update_curriculum(index.index.payload["goal_feature"], index.index.cluster_of_points)
        >>> rb.sample()["relative_goal"].shape
        torch.Size([32, 2])
    """

    def __init__(
        self,
        index: ReplayNeighbourIndex,
        replay_k: float = 4.0,
        *,
        num_candidates: int = 8,
        curriculum: ClusterSkewedGMM | None = None,
        use_curriculum: bool = True,
        weighting: str = "ratio",
        goal_key: str = "her_goal",
        mask_key: str = "her_mask",
    ) -> None:
        super().__init__("future", replay_k, goal_key=goal_key, mask_key=mask_key)
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}.")
        self.index = index
        self.num_candidates = int(num_candidates)
        self.curriculum = curriculum if curriculum is not None else ClusterSkewedGMM()
        self.use_curriculum = use_curriculum
        if weighting not in ("ratio", "density"):
            raise ValueError(f"weighting must be 'ratio' or 'density', got {weighting!r}.")
        self.weighting = weighting
        self._he_counts: torch.Tensor | None = None
        self._last_stats: dict[str, float] = {}

    # ------------------------------------------------------------------ drawing
    def sample(self, storage, batch_size):
        num_episodes, horizon = _episode_shape(storage)
        ep, t = self.draw_transitions(num_episodes, horizon, batch_size)
        mask = self.draw_mask(batch_size)
        goals = super().hindsight_goals(storage, ep, t, num_episodes, horizon)
        sel = mask.nonzero().squeeze(-1)
        if sel.numel():
            if self.use_curriculum and self.curriculum.is_fitted:
                goals[sel] = self.curriculum_goals(storage, ep[sel], t[sel], horizon)
            self._count_hindsight(storage, ep[sel], t[sel], goals[sel])
        info = {self.goal_key: goals, self.mask_key: mask}
        self.last_draw = dict(info)
        return (ep, t), info

    def curriculum_goals(self, storage, ep: torch.Tensor, t: torch.Tensor, horizon: int) -> torch.Tensor:
        """SIR over ``num_candidates`` future goals per transition, weighted by ``p_i``."""
        B, C = ep.shape[0], self.num_candidates
        ep_c = ep.repeat_interleave(C)
        t_c = t.repeat_interleave(C)
        offset = self._randint(horizon - t_c, B * C)
        cand = read_storage(storage, self.achieved_goal_key, (ep_c, t_c + offset)).view(B, C, -1)
        ag = read_storage(storage, "achieved_goal", (ep, t))
        feat = self.index.goal_feature(cand, ag.unsqueeze(1).expand_as(cand))
        logw = self.log_weights(feat.reshape(B * C, -1).to(torch.float32)).view(B, C)
        weights = torch.softmax(logw.double(), -1).float()
        choice = torch.multinomial(weights, 1, generator=self._generator()).squeeze(-1)
        return cand[torch.arange(B), choice]

    def _component_log_probs(self, x: torch.Tensor) -> torch.Tensor:
        """``log N_k(x)`` for every component, ``[N, K]``: Mahalanobis terms from cached
        Cholesky factors (one triangular solve per update of the curriculum, not per call)."""
        c = self.curriculum
        if getattr(self, "_chol_version", None) != c.num_updates:
            cov = c.covariance_matrix.double()
            chol = torch.linalg.cholesky(cov)
            self._inv_chol = torch.linalg.inv(chol).float()  # [K, G, G], L^-1
            self._log_norm = (
                -torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
                - 0.5 * cov.shape[-1] * math.log(2 * math.pi)
            ).float()
            self._loc = c.loc.float()
            self._chol_version = c.num_updates
        diff = x.unsqueeze(-2) - self._loc  # [N, K, G]
        z = torch.einsum("kij,nkj->nki", self._inv_chol, diff)
        return self._log_norm - 0.5 * z.square().sum(-1)

    def log_weights(self, goal_features: torch.Tensor) -> torch.Tensor:
        """Log SIR weights of candidate goal features.

        ``"ratio"`` (default): ``log p_{i+1}(g̃) - log q(g̃)`` with ``q = Σ_k p_he(k) N_k``,
        the same Gaussians weighted by the clusters of the hindsight experiences drawn so
        far (the proposal): resampling then moves the drawn goals toward ``p_{i+1}``.
        ``"density"``: ``log p_{i+1}(g̃)``, which also sharpens toward the GMM's modes.
        """
        lp = self._component_log_probs(goal_features.float())  # [N, K]
        log_target = torch.logsumexp(lp + self.curriculum.cluster_weights.clamp_min(1e-30).log(), -1)
        if self.weighting == "density":
            return log_target
        log_prop = torch.logsumexp(lp + self.curriculum.p_he.clamp_min(1e-30).log(), -1)
        return log_target - log_prop

    def _count_hindsight(self, storage, ep, t, goals) -> None:
        """Accumulates the cluster histogram of the hindsight experiences drawn (p_he)."""
        if self.index.is_empty:
            return
        td = TensorDict(
            {
                "observation": read_storage(storage, "observation", (ep, t)),
                "achieved_goal": read_storage(storage, "achieved_goal", (ep, t)),
                "desired_goal": goals,
            },
            [ep.shape[0]],
        )
        clusters = self.index.assign(td)
        k = self.index.index.num_clusters
        if self._he_counts is None or self._he_counts.numel() != k:
            self._he_counts = torch.zeros(k, dtype=torch.long)
        valid = clusters >= 0
        self._he_counts += torch.bincount(clusters[valid], minlength=k)

    @property
    def hindsight_counts(self) -> torch.Tensor:
        """Cluster histogram ``LongTensor[K]`` of the relabelled experiences drawn since the
        last curriculum update (or :meth:`reset_hindsight_counts`): ``p_he`` before smoothing."""
        k = self.index.index.num_clusters
        if self._he_counts is None or self._he_counts.numel() != k:
            return torch.zeros(k, dtype=torch.long)
        return self._he_counts.clone()

    @hindsight_counts.setter
    def hindsight_counts(self, counts: torch.Tensor | None) -> None:
        self._he_counts = None if counts is None else torch.as_tensor(counts, dtype=torch.long).clone()

    def reset_hindsight_counts(self) -> None:
        """Starts a new ``p_he`` histogram (as a curriculum update does)."""
        self._he_counts = None

    # ------------------------------------------------------------------ curriculum
    def update_curriculum(self, valid_goal_features: torch.Tensor, valid_clusters: torch.Tensor) -> dict[str, float]:
        """One step of Eq. 8: skew ``p_ve`` (of the valid experiences) with the ``p_he``
        counted since the last update and refit the GMM; resets the ``p_he`` counts."""
        k = self.index.index.num_clusters
        if k == 0 or valid_clusters.numel() == 0:
            return {}
        counts = (
            self._he_counts
            if self._he_counts is not None and self._he_counts.numel() == k
            else torch.zeros(k, dtype=torch.long)
        )
        sampled = torch.repeat_interleave(torch.arange(k), counts)
        self.curriculum.update(valid_goal_features.to(torch.float32), valid_clusters, sampled, k)
        self._he_counts = torch.zeros(k, dtype=torch.long)
        self._last_stats = {f"hcg/{key}": float(v) for key, v in self.curriculum.diagnostics().items()}
        return self._last_stats

    def diagnostics(self) -> dict[str, float]:
        return dict(self._last_stats)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "num_candidates": self.num_candidates,
            "curriculum": self.curriculum.state_dict() if self.curriculum.is_fitted else None,
            "he_counts": self._he_counts,
            "last_stats": self._last_stats,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        if state_dict.get("curriculum") is not None:
            self.curriculum.load_state_dict(state_dict["curriculum"])
        self._he_counts = state_dict.get("he_counts")
        self._last_stats = dict(state_dict.get("last_stats") or {})

    def dumps(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "hcg_sampler.pt")

    def loads(self, path: str | Path) -> None:
        path = Path(path) / "hcg_sampler.pt"
        if path.exists():
            self.load_state_dict(torch.load(path, weights_only=False))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(replay_k={self.replay_k}, num_candidates={self.num_candidates}, "
            f"alpha={self.curriculum.alpha}, use_curriculum={self.use_curriculum})"
        )
