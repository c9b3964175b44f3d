"""DDPG with the HCG value target of Eqs. 4 to 6."""
from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_hcg.objectives.bounds import (
    FAMILIARITY_RULES,
    check_bound_mode,
    hcg_next_value,
    likelihood,
    lipschitz_bound,
    lipschitz_violation,
    unfamiliar,
)
from torchrl_hcg.objectives.ddpg import GoalDDPGLoss

if TYPE_CHECKING:  # the data package imports objectives.bounds
    from torchrl_hcg.data.replay_index import ReplayNeighbourIndex

__all__ = ["HCGDDPGLoss", "native_bf16", "resolve_neighbour_dtype"]

NEIGHBOUR_DTYPES = ("auto", "bfloat16", "float32")


def native_bf16() -> bool:
    """Whether this CPU computes bf16 matrix products natively (AVX-512-BF16 or AMX).

    Without either, PyTorch emulates bf16 on the CPU, and autocast is slower than fp32
    (``benchmarks/hcg_overhead.py`` measured 6-12x on an AVX2 AMD EPYC, 0.53x on an AMX Xeon).

    Examples:
        >>> isinstance(native_bf16(), bool)
        True
    """
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)


def resolve_neighbour_dtype(name: str) -> torch.dtype:
    """The dtype of the neighbours' forward passes for a config value.

    ``"auto"`` is bf16 where :func:`native_bf16` holds and fp32 elsewhere;
    ``"bfloat16"`` and ``"float32"`` are taken as they are.

    Examples:
        >>> resolve_neighbour_dtype("float32")
        torch.float32
        >>> resolve_neighbour_dtype("auto") in (torch.float32, torch.bfloat16)
        True
    """
    if name not in NEIGHBOUR_DTYPES:
        raise ValueError(f"neighbour_dtype={name!r} is unknown; expected one of {list(NEIGHBOUR_DTYPES)}.")
    if name == "auto":
        return torch.bfloat16 if native_bf16() else torch.float32
    return {"bfloat16": torch.bfloat16, "float32": torch.float32}[name]


class HCGDDPGLoss(GoalDDPGLoss):
    """:class:`~torchrl_hcg.objectives.GoalDDPGLoss` whose bootstrap value is Eq. 6.

    For each next state ``(s_{t+1}, g̃)`` of the batch, its neighbours ``(s^i, g̃^i, a^i)``
    within ``ε1`` are taken from the index, and with the *target* networks:

    * ``F = 1 / max_i |Q'(s, g, π'(s, g)) - Q'(s^i, g^i, π'(s^i, g^i))|`` (Eq. 4);
    * if ``F > ε2`` (familiar) or there is no neighbour, the usual
      ``Q'(s_{t+1}, g, π'(s_{t+1}, g))``;
    * otherwise ``max_i [Q'(s^i, g^i, a^i) - L·d_i]`` (Eq. 6, second case).

    The target ``r + γ·value`` is then clipped to ``[-1/(1-γ), 0]`` as in the base class.
    Networks take the desired goal (and whatever ``goal_input`` adds), as the paper does
    ("in practice it takes g instead of g̃"); the neighbour search uses g̃.

    Values at indexed points depend only on the target networks, which move once per
    cycle: they are cached per indexed point and recomputed after
    :meth:`invalidate_cache` (call it after each target update; the trainer's
    :class:`~torchrl_hcg.trainers.HCGHook` does) or an index rebuild.

    Args:
        actor_network, value_network: as for :class:`~torchrl_hcg.objectives.GoalDDPGLoss`.
        index: the :class:`~torchrl_hcg.data.ReplayNeighbourIndex`.

    Keyword Args:
        lipschitz: ``L`` of Eqs. 5 and 6.
        eps2: likelihood threshold ``ε2``.
        bound_mode: ``"replace"`` (Eq. 6: the bound replaces the value of an unfamiliar
            next state) or ``"max"`` (it may only raise it); see
            :func:`~torchrl_hcg.objectives.bounds.hcg_next_value`.
        familiarity: when a next state is unfamiliar: ``"threshold"`` (``F <= ε2``, Eq. 6 as
            written) or ``"lipschitz"`` (its neighbours' values break Eq. 5,
            ``|Q' - Q'_i| > L·d_i`` for some ``i``: ε2 tied to L and the distances); see
            :func:`~torchrl_hcg.objectives.bounds.unfamiliar`.
        min_neighbours: the bound applies (and a point counts as valid for the curriculum)
            only with at least this many neighbours.
        use_bound: False gives the plain DDPG target (ablation) while still logging F.
        neighbour_dtype: ``torch.bfloat16`` runs the neighbours' forward passes under CPU
            autocast (see ``benchmarks/hcg_overhead.py`` for its error against fp32); it pays
            only on a CPU with native bf16, which :func:`resolve_neighbour_dtype` ``("auto")``
            checks.
        **kwargs: passed to :class:`~torchrl_hcg.objectives.GoalDDPGLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex
        >>> from torchrl_hcg.modules import make_goal_actor_critic
        >>> actor, critic, norm = make_goal_actor_critic(4, 2, 2, hidden=(16,))
        >>> index = ReplayNeighbourIndex(norm, NeighbourIndex(num_clusters=2))
        >>> loss = HCGDDPGLoss(actor, critic, index, gamma=0.9)
        >>> obs = {"observation": torch.zeros(3, 4), "desired_goal": torch.zeros(3, 2),
        ...        "achieved_goal": torch.zeros(3, 2)}
        >>> td = TensorDict({**obs, "action": torch.zeros(3, 2), "next": {**obs,
        ...     "reward": -torch.ones(3, 1), "done": torch.zeros(3, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(3, 1, dtype=torch.bool)}}, [3])
        >>> float(loss(td)["hcg/replaced_fraction"])  # empty index: no neighbours, usual target
        0.0
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        index: ReplayNeighbourIndex,
        *,
        lipschitz: float = 5.0,
        eps2: float = 1.0,
        bound_mode: str = "replace",
        familiarity: str = "threshold",
        min_neighbours: int = 1,
        use_bound: bool = True,
        neighbour_dtype: torch.dtype = torch.float32,
        **kwargs,
    ) -> None:
        super().__init__(actor_network, value_network, **kwargs)
        if lipschitz < 0:
            raise ValueError(f"lipschitz (L) must be >= 0, got {lipschitz}.")
        if eps2 < 0:
            raise ValueError(f"eps2 must be >= 0, got {eps2}.")
        if neighbour_dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"neighbour_dtype must be torch.float32 or torch.bfloat16, got {neighbour_dtype}.")
        self.__dict__["index"] = index
        self.lipschitz = float(lipschitz)
        self.eps2 = float(eps2)
        self.bound_mode = check_bound_mode(bound_mode, "bound_mode")
        if familiarity not in FAMILIARITY_RULES:
            raise ValueError(f"familiarity must be one of {list(FAMILIARITY_RULES)}, got {familiarity!r}.")
        if not isinstance(min_neighbours, int) or isinstance(min_neighbours, bool) or min_neighbours < 1:
            raise ValueError(f"min_neighbours must be an integer >= 1, got {min_neighbours!r}.")
        self.familiarity = familiarity
        self.min_neighbours = min_neighbours
        self.use_bound = use_bound
        self.neighbour_dtype = neighbour_dtype
        self._cache_version = -1
        self._cache_q_pi: torch.Tensor | None = None
        self._cache_q_a: torch.Tensor | None = None
        self._cache_ok: torch.Tensor | None = None

    # ------------------------------------------------------------------ cache
    def invalidate_cache(self) -> None:
        """Forget cached neighbour values (the target networks moved)."""
        self._cache_version = -1

    def _autocast(self):
        if self.neighbour_dtype is torch.bfloat16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def target_values(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(Q'(s, g, π'(s, g)), Q'(s, g, a))`` of the points in ``td`` with the target
        networks, in one batched critic call; the second is ``None`` if ``td`` has no action."""
        action_key = self.actor_network.out_keys[0]
        action = td.get(action_key, None)
        with self._autocast():
            pi = self.call_net("target_actor", td)
            if action is None:
                return self.call_net("target_value", td, **{action_key: pi}).squeeze(-1).float(), None
            sub = td.select(*self.value_network.in_keys, strict=False)
            sub = torch.cat([sub, sub], 0)
            both = torch.cat([action, pi.to(action.dtype)], 0)
            q = self.call_net("target_value", sub, **{action_key: both}).squeeze(-1).float()
        n = td.shape[0]
        return q[n:], q[:n]

    @torch.no_grad()
    def neighbour_values(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cached ``(Q'(s^i, g^i, π'(s^i, g^i)), Q'(s^i, g^i, a^i))`` of indexed points ``idx``."""
        m = self.index.num_points
        if self._cache_version != self.index.version or self._cache_ok is None or self._cache_ok.numel() != m:
            self._cache_q_pi = torch.zeros(m)
            self._cache_q_a = torch.zeros(m)
            self._cache_ok = torch.zeros(m, dtype=torch.bool)
            self._cache_version = self.index.version
        need = idx[~self._cache_ok[idx]].unique()
        if need.numel():
            q_pi, q_a = self.target_values(self.index.index.payload[need])
            self._cache_q_pi[need] = q_pi
            self._cache_q_a[need] = q_a
            self._cache_ok[need] = True
        return self._cache_q_pi[idx], self._cache_q_a[idx]

    # ------------------------------------------------------------------ Eq. 6
    @torch.no_grad()
    def bound_terms(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The per-transition terms of Eq. 6 for the next states of ``tensordict`` ``[B]``:
        ``value`` (the bootstrap value used), ``q_policy`` (``Q'(s', g, π'(s', g))``),
        ``replaced`` (``value`` comes from the bound), ``has_neighbours``, ``F`` (Eq. 4),
        ``bound`` (Eq. 6's second case) and the neighbours' ``mask`` ``[B, n]``, to see
        which transitions the bound acts on."""
        nxt = tensordict.get("next")
        q_policy = self._target_actor_value(nxt)
        if self.index.is_empty:
            none = torch.zeros(q_policy.shape, dtype=torch.bool)
            return {"value": q_policy, "q_policy": q_policy, "replaced": none, "has_neighbours": none,
                    "F": torch.full_like(q_policy, float("inf")), "bound": torch.full_like(q_policy, float("-inf")),
                    "mask": none.unsqueeze(-1)}
        nb = self.index.query(nxt, gather=False)
        mask, ids, dist = nb["mask"], nb["index"], nb["distance"]
        q_nb_pi = torch.zeros(mask.shape)
        q_nb_a = torch.zeros(mask.shape)
        if mask.any():
            q_nb_pi[mask], q_nb_a[mask] = self.neighbour_values(ids[mask])
        has_nb = mask.any(-1)
        F = likelihood(q_policy, q_nb_pi, mask)
        bound = lipschitz_bound(q_nb_a, dist, mask, self.lipschitz)
        flagged = self._unfamiliar(q_policy, q_nb_pi, dist, mask, F)
        value, replaced = hcg_next_value(q_policy, F, bound, has_nb, self.eps2, self.bound_mode,
                                         unfamiliar_mask=flagged)
        if not self.use_bound:
            value, replaced = q_policy, torch.zeros_like(replaced)
        return {"value": value, "q_policy": q_policy, "replaced": replaced, "has_neighbours": has_nb,
                "F": F, "bound": bound, "mask": mask, "unfamiliar": flagged}

    def _unfamiliar(self, q_self: torch.Tensor, q_nb: torch.Tensor, dist: torch.Tensor, mask: torch.Tensor,
                    F: torch.Tensor) -> torch.Tensor:
        """Where the bound applies, by ``familiarity`` and ``min_neighbours``."""
        if self.familiarity == "lipschitz":
            dist = dist.masked_fill(~mask, 0.0)  # invalid slots may hold inf; they are masked out anyway
            violation = lipschitz_violation(q_self, q_nb, dist, mask, self.lipschitz)
        else:
            violation = torch.full_like(q_self, -float("inf"))
        return unfamiliar(F, violation, mask.sum(-1), rule=self.familiarity, eps2=self.eps2,
                          min_neighbours=self.min_neighbours)

    @torch.no_grad()
    def next_state_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        terms = self.bound_terms(tensordict)
        if self.index.is_empty:
            zero = torch.zeros(())
            return terms["value"], {"hcg/replaced_fraction": zero, "hcg/neighbour_fraction": zero}
        q_policy, F, bound, has_nb, mask = (terms[k] for k in ("q_policy", "F", "bound", "has_neighbours", "mask"))
        finite_F = F[has_nb & torch.isfinite(F)]
        info = {
            "hcg/replaced_fraction": terms["replaced"].float().mean(),
            "hcg/neighbour_fraction": has_nb.float().mean(),
            "hcg/mean_neighbours": mask.sum(-1).float().mean(),
            "hcg/mean_F": finite_F.mean() if finite_F.numel() else torch.tensor(float("nan")),
            "hcg/unfamiliar_fraction": terms["unfamiliar"].float().mean(),
            "hcg/bound_gap": (bound - q_policy)[has_nb].mean() if has_nb.any() else torch.tensor(float("nan")),
        }
        return terms["value"], info

    @torch.no_grad()
    def validity(self, points: TensorDictBase, exclude: torch.Tensor | None = None) -> torch.Tensor:
        """Familiar (``F > ε2``, Eq. 4, or Eq. 5 unbroken with ``familiarity="lipschitz"``)
        augmented states ``points`` with at least ``min_neighbours`` indexed neighbours;
        points without neighbours are not valid (their visitation is unexplored)."""
        q_self, _ = self.target_values(points)
        nb = self.index.query(points, exclude=exclude, gather=False)
        mask = nb["mask"]
        q_nb = torch.zeros(mask.shape)
        if mask.any():
            q_nb[mask], _ = self.neighbour_values(nb["index"][mask])
        F = likelihood(q_self, q_nb, mask)
        flagged = self._unfamiliar(q_self, q_nb, nb["distance"], mask, F)
        return (mask.sum(-1) >= self.min_neighbours) & ~flagged
