"""Curriculum-guided Hindsight Experience Replay (Fang et al., 2019) as a HER-style TorchRL sampler.

CHER draws more HER ``future`` transitions than it needs and keeps a subset that
maximises a submodular trade-off between the diversity of the relabelled goals
(facility location on their nearest-neighbour graph) and their proximity to what the
agent achieved, the weight of proximity growing with the number of learning steps.
"""
from __future__ import annotations

import logging
import math
from typing import Any

import torch
from tensordict import NestedKey
from torchrl.data.replay_buffers.storages import Storage

from torchrl_hcg.data.her import HERSampler, _episode_shape, read_storage

logger = logging.getLogger(__name__)


def knn_similarity(
    goals: torch.Tensor, num_neighbours: int = 5, *, symmetric: bool = True, self_similarity: bool = True
) -> torch.Tensor:
    r"""Dense ``[..., N, N]`` similarity of a k-nearest-neighbour graph of ``goals [..., N, G]``.

    ``sim[i, j]`` is how well ``i`` covers ``j`` in the facility location of
    :func:`greedy_select`. With ``symmetric`` (the default), ``sim[i, j] = exp(−d_ij² /
    mean(d)²)`` when ``j`` is one of the ``num_neighbours`` nearest neighbours of ``i`` or
    ``i`` one of ``j``'s, 0 otherwise. With ``symmetric=False`` (the CHER code's directed
    graph), ``i`` covers ``j`` only when ``i`` is one of ``j``'s nearest neighbours.
    ``mean(d)`` is the mean length of the kNN edges (per leading index: every set of ``N``
    goals gets its own graph). ``self_similarity`` sets ``sim[i, i] = 1`` (an item covers
    itself; the CHER code's graph has no such edge: ``False``). When every edge has
    length 0 (identical goals) the edges get similarity 1.

    Examples:
        >>> import torch
        >>> sim = knn_similarity(torch.tensor([[0.0], [1.0], [10.0]]), num_neighbours=1)
        >>> (sim > 0).int()
        tensor([[1, 1, 0],
                [1, 1, 1],
                [0, 1, 1]], dtype=torch.int32)
        >>> (knn_similarity(torch.tensor([[0.0], [1.0], [10.0]]), 1, symmetric=False, self_similarity=False) > 0).int()
        tensor([[0, 1, 0],
                [1, 0, 1],
                [0, 0, 0]], dtype=torch.int32)
        >>> knn_similarity(torch.rand(4, 16, 3)).shape  # 4 independent sets of 16 goals
        torch.Size([4, 16, 16])
    """
    if goals.ndim < 2:
        raise ValueError(f"goals must have shape [..., N, G], got {tuple(goals.shape)}.")
    if num_neighbours < 1:
        raise ValueError(f"num_neighbours must be >= 1, got {num_neighbours}.")
    n = goals.shape[-2]
    x = goals.to(torch.float32)
    eye = torch.eye(n, dtype=torch.float32, device=goals.device).expand(*goals.shape[:-2], n, n)
    k = min(num_neighbours, n - 1)
    if k == 0:
        return eye.clone() if self_similarity else torch.zeros_like(eye)
    dist = torch.cdist(x, x)
    dist.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
    d, idx = dist.topk(k, dim=-1, largest=False)
    scale = d.mean(dim=(-2, -1), keepdim=True).pow(2).clamp_min(1e-12)
    # knn[i, j] > 0: j is one of i's nearest neighbours, so j covers i
    knn = torch.zeros_like(eye).scatter_(-1, idx, torch.exp(-d.pow(2) / scale))
    sim = torch.maximum(knn, knn.transpose(-2, -1)) if symmetric else knn.transpose(-2, -1).contiguous()
    return torch.maximum(sim, eye) if self_similarity else sim


def facility_location(sim: torch.Tensor, gain_bias: torch.Tensor, subset: torch.Tensor) -> torch.Tensor:
    """``F(S) = Σ_j max_{i∈S} sim[i, j] + Σ_{i∈S} gain_bias[i]`` (``F(∅) = 0``)."""
    subset = torch.as_tensor(subset, dtype=torch.long)
    if subset.numel() == 0:
        return sim.new_zeros(())
    return sim[subset].max(0).values.sum() + gain_bias[subset].sum()


def greedy_select(
    sim: torch.Tensor,
    gain_bias: torch.Tensor,
    k: int,
    *,
    stochastic: bool = False,
    epsilon: float = 0.1,
    subset_size: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    r"""Greedy maximisation of ``F(S) = Σ_j max_{i∈S} sim[i, j] + Σ_{i∈S} gain_bias[i]``, ``|S| = k``.

    Each of the ``k`` steps adds the item of largest marginal gain
    ``Δ(i | S) = Σ_j (sim[i, j] − c_j)⁺ + gain_bias[i]`` with ``c_j = max_{i∈S} sim[i, j]``
    (vectorised over the candidates), even when the best gain is negative, so exactly
    ``k`` distinct items are returned in the order they were picked. For ``gain_bias ≥ 0``
    (or 0) ``F`` is monotone submodular and plain greedy is within ``1 − 1/e`` of the optimum.
    Leading dimensions are independent problems solved together (``sim [..., N, N]``,
    ``gain_bias [..., N]`` -> ``[..., k]``).

    ``stochastic=True`` is the lazier-than-lazy (stochastic) greedy of Mirzasoleiman et
    al. (2015): each step evaluates only a random subset of
    ``ceil(N / k · ln(1/epsilon))`` not-yet-selected items, drawn with ``generator``
    (``1 − 1/e − epsilon`` in expectation for monotone ``F``), or ``subset_size`` items
    when given (the CHER code evaluates 3 per step); a subset at least as large as what
    is left is the plain greedy step.

    Args:
        sim: ``[..., N, N]`` non-negative similarities, ``sim[i, j]``: how well ``i`` covers ``j``.
        gain_bias: ``[..., N]`` modular term added per selected item.
        k: number of items to select, ``1 <= k <= N``.

    Keyword Args:
        stochastic: lazier-than-lazy greedy instead of plain greedy.
        epsilon: its accuracy parameter in ``(0, 1)``.
        subset_size: items evaluated per stochastic step, instead of the one ``epsilon`` sets.
        generator: random generator of the stochastic subsets.

    Returns:
        ``LongTensor [..., k]`` of selected indices.

    Examples:
        >>> import torch
        >>> sim = torch.tensor([[1.0, 0.9, 0.0], [0.9, 1.0, 0.0], [0.0, 0.0, 1.0]])
        >>> greedy_select(sim, torch.zeros(3), 2)
        tensor([0, 2])
        >>> greedy_select(torch.stack([sim, sim.flip(0, 1)]), torch.zeros(2, 3), 2)
        tensor([[0, 2],
                [1, 0]])
    """
    if sim.ndim < 2 or sim.shape[-1] != sim.shape[-2]:
        raise ValueError(f"sim must be square [..., N, N] matrices, got shape {tuple(sim.shape)}.")
    n = sim.shape[-1]
    if gain_bias.shape != sim.shape[:-1]:
        raise ValueError(
            f"gain_bias must have shape {list(sim.shape[:-1])} (one per candidate), got {tuple(gain_bias.shape)}."
        )
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, N={n}], got {k}.")
    if bool((sim < 0).any()):
        raise ValueError("sim must be non-negative (facility location needs sim >= 0).")
    if stochastic and not 0.0 < epsilon < 1.0:
        raise ValueError(f"epsilon must be in (0, 1), got {epsilon}.")
    if subset_size is not None and subset_size < 1:
        raise ValueError(f"subset_size must be >= 1 (items evaluated per greedy step), got {subset_size}.")
    lead = sim.shape[:-2]
    sim = sim.to(torch.float32).reshape(-1, n, n)
    bias = gain_bias.to(device=sim.device, dtype=torch.float32).reshape(-1, n)
    b = sim.shape[0]
    rows = torch.arange(b, device=sim.device)
    cover = torch.zeros(b, n, dtype=torch.float32, device=sim.device)
    available = torch.ones(b, n, dtype=torch.bool, device=sim.device)
    if not stochastic:
        subset_size = n
    elif subset_size is None:
        subset_size = math.ceil(n / k * math.log(1.0 / epsilon))
    chosen = torch.empty(b, k, dtype=torch.long, device=sim.device)
    # random subset keys of every step, drawn at once (only used while subset_size < items left)
    all_keys = torch.rand(k, b, n, generator=generator).to(sim.device) if subset_size < n else None
    for step in range(k):
        if subset_size >= n - step:
            gains = (sim - cover.unsqueeze(1)).clamp_min(0.0).sum(-1) + bias
            best = gains.masked_fill(~available, float("-inf")).argmax(-1)
        else:
            keys = all_keys[step].masked_fill(~available, 2.0)  # taken items: never among the smallest
            cand = keys.topk(subset_size, dim=-1, largest=False).indices  # [b, s]
            rows_c = sim.gather(1, cand.unsqueeze(-1).expand(b, subset_size, n))  # [b, s, n]
            gains = (rows_c - cover.unsqueeze(1)).clamp_min(0.0).sum(-1) + bias.gather(1, cand)
            best = cand.gather(1, gains.argmax(-1, keepdim=True)).squeeze(-1)
        chosen[:, step] = best
        available[rows, best] = False
        cover = torch.maximum(cover, sim[rows, best])
    return chosen.reshape(*lead, k)


class CHERSampler(HERSampler):
    r"""CHER: HER ``future`` candidates filtered by a diversity/proximity curriculum.

    For a batch of size ``B`` the sampler draws candidate transitions exactly as
    :class:`~torchrl_hcg.data.HERSampler` (``(e, t)`` uniform, relabel mask with
    probability ``1 − 1/(1 + replay_k)``, HER ``future`` goals), ``num_candidates`` for
    every ``num_selected`` it keeps (CHER's 128 → 64), and keeps ``B`` of them by greedy
    maximisation (:func:`greedy_select`), within each group of candidates, of

    .. math::
        F(S) = \sum_{j \le N} \max_{i \in S} \mathrm{sim}(g_i, g_j)
               \;-\; \lambda \sum_{i \in S} \lVert g_i - ag_i \rVert,
        \qquad \lambda = (1 + \text{lambda_growth})^{\text{learning_step}}

    * ``g_i`` is the goal transition ``i`` is trained on: the HER goal where the mask is
      set and the stored ``desired_goal`` where it is not, so un-relabelled candidates
      compete in both terms with their original goal; the returned ``her_mask`` keeps
      HER's meaning (unset: keep the stored goal).
    * diversity: facility location on the symmetrised kNN graph of the candidates' goals
      (:func:`knn_similarity`, ``sim = exp(−d²/mean(d)²)`` on ``num_neighbours`` edges).
    * proximity: distance of ``g_i`` to the transition's achieved goal
      ``proximity_achieved_goal_key`` (the pre-step ``achieved_goal``, baselines'
      ``transitions['ag']``), entering with a minus sign: goals close to what was
      achieved are preferred, more and more as ``λ`` grows (facts.md's description of
      CHER's code: diversity − λ · proximity).
    * ``learning_step`` counts gradient steps: one per :meth:`sample` call, or ``m`` for a
      call of ``m * step_batch_size`` rows; the step with ``learning_step = s`` uses
      ``λ = (1 + lambda_growth)^s``.

    Groups (``grouped=True``, the default): a batch of 256 is 4 independent selections of
    64 out of 128 candidates, CHER's own selection size, solved together (batched
    greedy: 64 steps over ``[4, 128, 128]``; memory and time linear in ``B``).
    ``grouped=False``: one selection of ``B`` out of ``2B`` (``O(B²)`` memory, ``B``
    steps). See :meth:`groups_for`.

    By default the greedy is CHER's lazier-than-lazy (stochastic) greedy, drawn with the
    buffer's generator; ``stochastic=False`` runs the plain greedy.
    ``num_neighbours=1, symmetric=False, self_similarity=False, subset_size=3`` is the
    selection of the CHER code (``docs/method.md`` §7 lists the differences).

    Args:
        replay_k: HER ratio (relabel probability ``1 − 1/(1 + replay_k)``).

    Keyword Args:
        num_candidates, num_selected: the candidate:selected ratio (CHER: 128, 64).
        num_neighbours: k of the kNN graph.
        lambda_growth: ``λ = (1 + lambda_growth)^learning_step`` (CHER: 1e-4).
        lambda_reset_every: restart ``learning_step`` at 0 after this many :meth:`sample`
            calls (``None``: never). The CHER code resets it at the start of every epoch
            (``train.py``: ``config_cur.learning_step = 0``), so there λ only climbs from 1 to
            about 1.23 within an epoch of 2,050 sample calls instead of growing all run.
        stochastic, epsilon: lazier-than-lazy greedy and its accuracy.
        subset_size: items evaluated per stochastic greedy step (``None``: set by
            ``epsilon``, 5 for 128 -> 64; the CHER code: 3).
        symmetric, self_similarity: the kNN graph of :func:`knn_similarity` (defaults:
            symmetrised, items cover themselves; the CHER code: ``num_neighbours=1``,
            directed, no self edge).
        grouped: independent selections of ``num_candidates -> num_selected`` (default)
            instead of one selection over the whole batch's candidates.
        step_batch_size: the batch of one gradient step, if a caller may draw several
            steps' batches in one call (the trainer's ``optim.sample_block``: one
            ``sample(40 * B)`` a cycle). A call of ``m * step_batch_size`` rows (``m > 1``)
            is then ``m`` steps, as ``m`` calls of ``step_batch_size`` would be: ``m``
            selections of their own, each with its step's ``λ``, ``learning_step``
            advanced by ``m`` (restarts included), the rows of step ``i`` in slice ``i``.
            Any other size is one step. ``None``: every call is one step.
        achieved_goal_key: post-step achieved goals, source of the HER goals.
        proximity_achieved_goal_key: achieved goal the proximity is measured to.
        desired_goal_key: stored goal of un-relabelled candidates.
        goal_key, mask_key: info keys, as for HER.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import make_episode_buffer
        >>> sampler = CHERSampler()
        >>> rb = make_episode_buffer(capacity=100, horizon=5, sampler=sampler, batch_size=8,
        ...     generator=torch.Generator().manual_seed(0))
        >>> ag = torch.rand(4, 5, 2)
        >>> _ = rb.extend(TensorDict({"achieved_goal": ag, "desired_goal": torch.rand(4, 5, 2),
        ...     "next": {"achieved_goal": ag}}, [4, 5]))
        >>> batch = rb.sample()
        >>> batch["her_goal"].shape, sampler.last_num_candidates, sampler.learning_step
        (torch.Size([8, 2]), 16, 1)
    """

    def __init__(
        self,
        replay_k: float = 4.0,
        *,
        num_candidates: int = 128,
        num_selected: int = 64,
        num_neighbours: int = 5,
        lambda_growth: float = 1e-4,
        lambda_reset_every: int | None = None,
        stochastic: bool = True,
        epsilon: float = 0.1,
        subset_size: int | None = None,
        symmetric: bool = True,
        self_similarity: bool = True,
        grouped: bool = True,
        step_batch_size: int | None = None,
        achieved_goal_key: NestedKey = ("next", "achieved_goal"),
        proximity_achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        goal_key: str = "her_goal",
        mask_key: str = "her_mask",
    ) -> None:
        super().__init__("future", replay_k, achieved_goal_key=achieved_goal_key, goal_key=goal_key, mask_key=mask_key)
        if num_selected < 1 or num_candidates < num_selected:
            raise ValueError(
                f"Expected 1 <= num_selected <= num_candidates, got num_selected={num_selected}, "
                f"num_candidates={num_candidates}."
            )
        if num_neighbours < 1:
            raise ValueError(f"num_neighbours must be >= 1, got {num_neighbours}.")
        if lambda_growth < 0:
            raise ValueError(f"lambda_growth must be >= 0, got {lambda_growth}.")
        if stochastic and not 0.0 < epsilon < 1.0:
            raise ValueError(f"epsilon must be in (0, 1), got {epsilon}.")
        if subset_size is not None and subset_size < 1:
            raise ValueError(f"subset_size must be >= 1 or None, got {subset_size}.")
        self.num_candidates = int(num_candidates)
        self.num_selected = int(num_selected)
        self.num_neighbours = int(num_neighbours)
        self.lambda_growth = float(lambda_growth)
        if lambda_reset_every is not None and (not isinstance(lambda_reset_every, int) or lambda_reset_every < 1):
            raise ValueError(f"lambda_reset_every must be None or an integer >= 1, got {lambda_reset_every!r}.")
        self.lambda_reset_every = lambda_reset_every
        self.stochastic = bool(stochastic)
        self.epsilon = float(epsilon)
        self.subset_size = None if subset_size is None else int(subset_size)
        self.symmetric = bool(symmetric)
        self.self_similarity = bool(self_similarity)
        self.grouped = bool(grouped)
        if step_batch_size is not None and (not isinstance(step_batch_size, int) or step_batch_size < 1):
            raise ValueError(f"step_batch_size must be None or an integer >= 1, got {step_batch_size!r}.")
        self.step_batch_size = step_batch_size
        self.proximity_achieved_goal_key = proximity_achieved_goal_key
        self.desired_goal_key = desired_goal_key
        self.learning_step = 0
        self.last_num_candidates: int | None = None
        self.last_lambda: float | None = None
        self._last_stats: dict[str, float] = {}

    @property
    def current_lambda(self) -> float:
        """``λ`` of the next :meth:`sample` call: ``(1 + lambda_growth)^learning_step``."""
        return (1.0 + self.lambda_growth) ** self.learning_step

    def groups_for(self, batch_size: int) -> tuple[int, int, int]:
        """``(groups, selected per group, candidates per group)`` of a batch.

        Grouped (the default): ``G = ceil(B / num_selected)`` independent selections of
        ``k = ceil(B / G)`` out of ``ceil(k · num_candidates / num_selected)`` candidates
        (for ``B = 256``: 4 × (128 → 64), CHER's own selection size). Not grouped: one
        selection of ``B`` out of ``ceil(B · num_candidates / num_selected)``.
        """
        if not self.grouped:
            return 1, batch_size, math.ceil(batch_size * self.num_candidates / self.num_selected)
        groups = math.ceil(batch_size / self.num_selected)
        k = math.ceil(batch_size / groups)
        return groups, k, math.ceil(k * self.num_candidates / self.num_selected)

    def candidates_for(self, batch_size: int) -> int:
        """How many candidate transitions a batch of ``batch_size`` draws."""
        groups, _, per_group = self.groups_for(batch_size)
        return groups * per_group

    def steps_in(self, batch_size: int) -> int:
        """How many gradient steps a :meth:`sample` call of ``batch_size`` rows counts as
        (see ``step_batch_size``)."""
        b = self.step_batch_size
        if b is None or batch_size <= b or batch_size % b:
            return 1
        return batch_size // b

    def _next_lambda(self) -> float:
        """``λ`` of the current step; then advances ``learning_step`` (with its restart)."""
        lam = self.current_lambda
        self.learning_step += 1
        if self.lambda_reset_every is not None and self.learning_step >= self.lambda_reset_every:
            self.learning_step = 0  # the CHER code's per-epoch restart of its curriculum
        return lam

    def sample(self, storage: Storage, batch_size: int) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        num_episodes, horizon = _episode_shape(storage)
        steps = self.steps_in(batch_size)
        per_step = batch_size // steps
        groups_per_step, k, per_group = self.groups_for(per_step)
        groups = steps * groups_per_step
        n = groups * per_group
        ep, t = self.draw_transitions(num_episodes, horizon, n)
        mask = self.draw_mask(n)
        her_goals = self.hindsight_goals(storage, ep, t, num_episodes, horizon)
        mask = mask.to(her_goals.device)  # cpu draws, the storage's device (HERSampler.sample)
        desired = read_storage(storage, self.desired_goal_key, (ep, t))
        goals = torch.where(mask.unsqueeze(-1), her_goals, desired.to(her_goals.dtype))
        achieved = read_storage(storage, self.proximity_achieved_goal_key, (ep, t))
        proximity = (goals.float() - achieved.float()).norm(dim=-1)
        lams = [self._next_lambda() for _ in range(steps)]
        if steps == 1:
            lam = lams[0]
        else:  # each step's groups with that step's λ
            lam = torch.tensor(lams, dtype=proximity.dtype, device=proximity.device)
            lam = lam.repeat_interleave(groups_per_step).unsqueeze(-1)
        sim = knn_similarity(
            goals.reshape(groups, per_group, -1), self.num_neighbours,
            symmetric=self.symmetric, self_similarity=self.self_similarity,
        )
        picked = greedy_select(
            sim, -lam * proximity.reshape(groups, per_group), k, stochastic=self.stochastic,
            epsilon=self.epsilon, subset_size=self.subset_size, generator=self._generator(),
        )
        offsets = torch.arange(groups, device=picked.device).unsqueeze(-1) * per_group
        # greedy order inside each group: each step's last group's latest picks are dropped first
        sel = (picked + offsets).reshape(steps, groups_per_step * k)[:, :per_step].reshape(-1).to(ep.device)
        # the kept set in draw order (the set is what CHER selects; its order is free): a
        # selection that keeps every candidate then returns HER's batch unchanged. Step i's
        # candidates precede step i + 1's, so the sort keeps step i's rows in slice i.
        sel = sel.sort().values
        self.last_num_candidates = n
        self.last_lambda = lams[0]
        self._last_stats = {
            "cher/lambda": lams[0],
            "cher/proximity_selected": float(proximity[sel].mean()),
            "cher/proximity_candidates": float(proximity.mean()),
        }
        info = {self.goal_key: her_goals[sel], self.mask_key: mask[sel]}
        self.last_draw = dict(info)
        return (ep[sel], t[sel]), info

    def diagnostics(self) -> dict[str, float]:
        """λ and the mean proximity of the last selection and of its candidates."""
        return dict(self._last_stats)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "learning_step": self.learning_step,
            "lambda_growth": self.lambda_growth,
            "num_candidates": self.num_candidates,
            "num_selected": self.num_selected,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self.learning_step = int(state_dict.get("learning_step", 0))
        self.lambda_growth = float(state_dict.get("lambda_growth", self.lambda_growth))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(replay_k={self.replay_k}, num_candidates={self.num_candidates}, "
            f"num_selected={self.num_selected}, num_neighbours={self.num_neighbours}, "
            f"learning_step={self.learning_step}, stochastic={self.stochastic}, subset_size={self.subset_size}, "
            f"symmetric={self.symmetric}, self_similarity={self.self_similarity}, grouped={self.grouped}, "
            f"step_batch_size={self.step_batch_size})"
        )
