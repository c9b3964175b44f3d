"""The HCG neighbour index over an episode replay buffer (Section 3.2, Algorithm 1)."""
from __future__ import annotations

import logging
import time

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from torchrl_hcg.data.her import HERSampler, _episode_shape, read_storage
from torchrl_hcg.data.neighbour_index import NeighbourIndex
from torchrl_hcg.modules.models import GoalNormalizer

logger = logging.getLogger(__name__)

GOAL_SPACES = ("relative", "absolute")
PAYLOAD_KEYS = ("observation", "desired_goal", "achieved_goal", "action")


class ReplayNeighbourIndex:
    """Builds a :class:`~torchrl_hcg.data.NeighbourIndex` from the transitions of an episode buffer.

    The indexed set (Algorithm 1 stores both) holds ``max_points`` augmented states
    ``(s_t, g̃)`` of uniformly drawn stored transitions: a fraction ``1 - hindsight_fraction``
    under their original goal and the rest under a hindsight goal drawn at build time
    (HER ``future``: ``ag_{t'+1}``, ``t'`` uniform in ``[t, T-1]``). Features are the
    *normalised* observation and relative goal (``goal_space="relative"``, Section 3.1)
    or absolute goal (``"absolute"``, the ablation), computed with the current
    normaliser statistics. Each point keeps the raw ``observation``, ``desired_goal``,
    ``achieved_goal`` and executed ``action`` so the critic can be evaluated there, and
    the raw goal feature (``goal_feature``) for the curriculum.

    Queries normalise with the statistics of the moment; they drift slowly, and the
    index is rebuilt every few episodes (see :class:`~torchrl_hcg.trainers.HCGHook`).

    Args:
        normalizer: the networks' shared :class:`~torchrl_hcg.modules.GoalNormalizer`.
        index: the FAISS index (its ``state_weight``, ``num_clusters``, ``num_neighbours``
            and ``radius`` are the paper's ``l``, ``K``, ``n`` and ``ε1``).

    Keyword Args:
        max_points: indexed points per build.
        hindsight_fraction: share of indexed points under hindsight goals.
        goal_space: ``"relative"`` (g̃ = g - g_s) or ``"absolute"`` (g).
        min_episodes: below this many stored episodes the index stays empty.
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
        normalizer: GoalNormalizer,
        index: NeighbourIndex | None = None,
        *,
        max_points: int = 100_000,
        hindsight_fraction: float = 0.5,
        goal_space: str = "relative",
        min_episodes: int = 1,
        achieved_goal_key=("next", "achieved_goal"),
        generator: torch.Generator | None = None,
    ) -> None:
        if goal_space not in GOAL_SPACES:
            raise ValueError(f"goal_space must be one of {GOAL_SPACES}, got {goal_space!r}.")
        if not 0.0 <= hindsight_fraction <= 1.0:
            raise ValueError(f"hindsight_fraction must be in [0, 1], got {hindsight_fraction}.")
        if max_points <= 0:
            raise ValueError(f"max_points must be positive, got {max_points}.")
        self.normalizer = normalizer
        self.index = index if index is not None else NeighbourIndex()
        self.max_points = int(max_points)
        self.hindsight_fraction = float(hindsight_fraction)
        self.goal_space = goal_space
        self.min_episodes = int(min_episodes)
        self.achieved_goal_key = achieved_goal_key
        self.generator = generator
        self.version = 0
        self.last_build_s = 0.0
        self.is_hindsight = torch.zeros(0, dtype=torch.bool)

    # ------------------------------------------------------------------ features
    def goal_feature(self, desired_goal: torch.Tensor, achieved_goal: torch.Tensor) -> torch.Tensor:
        """The raw goal coordinate of an augmented state: g̃ = g - g_s, or g."""
        return desired_goal - achieved_goal if self.goal_space == "relative" else desired_goal

    @torch.no_grad()
    def features(
        self, observation: torch.Tensor, desired_goal: torch.Tensor, achieved_goal: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.normalizer.obs(observation)
        if self.goal_space == "relative":
            g = self.normalizer.rel_goal(desired_goal - achieved_goal)
        else:
            g = self.normalizer.goal(desired_goal)
        return s, g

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
        m = min(self.max_points, n_eps * T * 2)
        # the same uniform transitions and HER-future goal times as the replay sampler
        draws = HERSampler("future", achieved_goal_key=self.achieved_goal_key, generator=self.generator)
        ep, t = draws.draw_transitions(n_eps, T, m)
        idx = (ep, t)
        data = TensorDict({k: read_storage(storage, k, idx) for k in PAYLOAD_KEYS}, [m])
        n_her = int(round(m * self.hindsight_fraction))
        if n_her:
            goals = read_storage(
                storage, self.achieved_goal_key, draws.draw_goal_times(ep[:n_her], t[:n_her], n_eps, T)
            )
            data["desired_goal"][:n_her] = goals
        data.set("goal_feature", self.goal_feature(data["desired_goal"], data["achieved_goal"]))
        s, gf = self.features(data["observation"], data["desired_goal"], data["achieved_goal"])
        self.index.build(s, gf, data)
        self.is_hindsight = torch.arange(m) < n_her
        self.version += 1
        self.last_build_s = time.perf_counter() - t0
        logger.debug("HCG index rebuilt: %d points, %d clusters, %.2fs", m, self.index.num_clusters, self.last_build_s)

    # ------------------------------------------------------------------ queries
    def query(self, td: TensorDictBase, *, exclude: torch.Tensor | None = None, gather: bool = True) -> TensorDict:
        """Neighbours ``[B, n]`` of the augmented states in ``td`` (raw keys ``observation``,
        ``desired_goal``, ``achieved_goal``); ``gather=False`` returns only their ``index``,
        ``distance`` and ``mask``."""
        s, g = self.features(td.get("observation"), td.get("desired_goal"), td.get("achieved_goal"))
        return self.index.query(s, g, exclude=exclude, gather=gather)

    def assign(self, td: TensorDictBase) -> torch.Tensor:
        """Nearest k-means cluster of each augmented state in ``td`` (``-1`` if the index is empty)."""
        s, g = self.features(td.get("observation"), td.get("desired_goal"), td.get("achieved_goal"))
        return self.index.assign(s, g)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(points={self.num_points}, goal_space={self.goal_space!r}, "
            f"max_points={self.max_points}, index={self.index!r})"
        )
