"""TorchRL value estimators of the goal tasks: baselines HER's clipped TD(0) target and HCG's
Eq. 6 target.

Both are :class:`~torchrl.objectives.value.TD0Estimator` subclasses, so any TorchRL loss that
takes a value estimator (``loss.make_value_estimator(estimator)``: ``DDPGLoss``, ``TD3Loss``,
``SACLoss``, ...) can use them, and :class:`~torchrl_hcg.objectives.GoalDDPGLoss` /
:class:`~torchrl_hcg.objectives.HCGDDPGLoss` use them by default.

The bootstrap value ``V(s')`` they start from is, as for TorchRL's estimators, the
``next_value`` argument of :meth:`~ClippedTD0Estimator.value_estimate`, else
``("next", tensor_keys.value)`` of the input (what ``TD3Loss`` writes: its twin-critic
minimum), else the output of ``value_network`` on the next state.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives.value import TD0Estimator

from torchrl_hcg.objectives.bounds import (
    FAMILIARITY_RULES,
    check_bound_mode,
    hcg_next_value,
    likelihood,
    lipschitz_bound,
    lipschitz_violation,
    tied_eps2,
    unfamiliar,
)

if TYPE_CHECKING:  # for annotations only
    from torchrl_hcg.data.replay_index import ReplayNeighbourIndex

__all__ = ["ClippedTD0Estimator", "HCGValueEstimator", "TargetValues", "TargetQValues"]

#: ``target_values(points) -> (Q'(s, g, π'(s, g)), Q'(s, g, a) or None)`` of a batch of
#: (indexed) points with the target networks; the second is ``None`` when ``points`` hold no action
TargetValues = Callable[[TensorDictBase], "tuple[torch.Tensor, torch.Tensor | None]"]

#: where :class:`HCGValueEstimator` computes Eq. 6's bound (its ``bound_values``)
BOUND_VALUES = ("unfamiliar", "all")


def check_bound_values(value: str, name: str = "bound_values") -> str:
    """``value`` if it is one of :data:`BOUND_VALUES`, else a ``ValueError`` naming it."""
    if value not in BOUND_VALUES:
        raise ValueError(f"{name} must be one of {list(BOUND_VALUES)}, got {value!r}.")
    return value


def _own_fields(cls: type) -> type:
    """Repeats the inherited fields' defaults in a keys dataclass's own ``__dict__``, where
    TorchRL's ``set_keys`` looks a key name up."""
    for f in fields(cls):
        if f.name not in cls.__dict__:
            setattr(cls, f.name, f.default)
    return cls


class ClippedTD0Estimator(TD0Estimator):
    """TD(0) target ``clip(r + γ·(1 - terminated)·V(s'), clip_min, clip_max)``.

    Baselines HER clips its targets to ``[-1/(1-γ), 0]``, the range of the return of a
    −1/0 sparse reward (``clip_return``); those are the defaults. Subclasses change
    ``V(s')`` by overriding :meth:`bootstrap_value`.

    The ``value`` key defaults to ``"state_action_value"`` (TorchRL's estimators:
    ``"state_value"``): these targets are for Q-value losses (DDPG, TD3, SAC).

    Keyword Args:
        gamma: discount factor.
        value_network: the module giving ``V(s')`` from a next state (``None``: read
            ``("next", value)`` or take ``next_value``, as ``DDPGLoss``/``TD3Loss`` give it).
        clip_min: lower clip; ``None`` (default) is ``-1/(1-γ)``, ``-math.inf`` disables it.
        clip_max: upper clip (default ``0.0``); ``None`` or ``math.inf`` disables it.
        **kwargs: passed to :class:`~torchrl.objectives.value.TD0Estimator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> est = ClippedTD0Estimator(gamma=0.9)
        >>> td = TensorDict({"next": {"reward": torch.tensor([[-1.0], [0.0], [-1.0]]),
        ...     "done": torch.zeros(3, 1, dtype=torch.bool), "terminated": torch.zeros(3, 1, dtype=torch.bool),
        ...     "state_action_value": torch.tensor([[-5.0], [5.0], [-100.0]])}}, [3])
        >>> est.value_estimate(td).squeeze(-1)  # -1 - 4.5; 4.5 clipped to 0; -91 clipped to -10
        tensor([ -5.5000,   0.0000, -10.0000])
    """

    @dataclass
    class _AcceptedKeys(TD0Estimator._AcceptedKeys):
        """TorchRL's keys of :class:`~torchrl.objectives.value.TD0Estimator`, with ``value``
        defaulting to ``"state_action_value"`` (every field is repeated: ``set_keys`` accepts
        the names defined in this class)."""

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_action_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"
        sample_log_prob: NestedKey | None = None

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        gamma: float,
        value_network: TensorDictModule | None = None,
        clip_min: float | None = None,
        clip_max: float | None = 0.0,
        **kwargs,
    ) -> None:
        gamma = float(gamma)
        if clip_min is None and not 0.0 < gamma < 1.0:
            raise ValueError(f"clip_min=None (-1/(1-gamma)) needs gamma in (0, 1), got {gamma}.")
        super().__init__(gamma=gamma, value_network=value_network, **kwargs)
        self.clip_min = -1.0 / (1.0 - gamma) if clip_min is None else float(clip_min)
        self.clip_max = math.inf if clip_max is None else float(clip_max)
        if self.clip_min > self.clip_max:
            raise ValueError(f"clip_min={self.clip_min} is above clip_max={self.clip_max}.")

    @property
    def bounds(self) -> tuple[float, float]:
        """``(clip_min, clip_max)``."""
        return self.clip_min, self.clip_max

    def bootstrap_value(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        """``V(s')`` used in the target, from the next-state value ``next_value`` (``[*B, 1]``)
        of the transitions ``tensordict``: ``next_value`` itself here."""
        return next_value

    def value_estimate(
        self,
        tensordict: TensorDictBase,
        target_params: TensorDictBase | None = None,
        next_value: torch.Tensor | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """The clipped TD(0) target ``[*B, 1]`` (see the class); ``next_value`` (``[*B, 1]``)
        is the next-state value before :meth:`bootstrap_value`."""
        if next_value is None:
            next_value = self._next_value(tensordict, target_params, kwargs=kwargs)
        next_value = self.bootstrap_value(tensordict, next_value)
        target = super().value_estimate(tensordict, next_value=next_value)
        return target.clamp(self.clip_min, self.clip_max)


class HCGValueEstimator(ClippedTD0Estimator):
    """The clipped TD(0) target whose ``V(s')`` is HCG's Eq. 6.

    For each next state ``(s_{t+1}, g̃)`` with value ``Q'(s_{t+1}, g, π'(s_{t+1}, g))`` (the
    loss's next value), its neighbours ``(s^i, g̃^i, a^i)`` within ``ε1`` are taken from the
    index and, with the target networks (``target_values``):

    * ``F = 1 / max_i |Q'(s, g, π'(s, g)) - Q'(s^i, g^i, π'(s^i, g^i))|`` (Eq. 4);
    * familiar (``F > ε2``) or no neighbour: the next value as it is;
    * otherwise ``max_i [Q'(s^i, g^i, a^i) - L·d_i]`` (Eq. 6, second case).

    The target ``r + γ·V(s')`` is then clipped as by :class:`ClippedTD0Estimator`.
    Neighbour values depend only on the target networks: they are cached per indexed point
    until :meth:`invalidate_cache` (call it after every target update;
    :class:`~torchrl_hcg.data.HCGUpdater` does) or an index rebuild. It also has what
    :class:`~torchrl_hcg.data.HCGUpdater` needs of a loss (``index``, :meth:`validity`,
    :meth:`invalidate_cache`), so an updater can drive it without a project loss.

    The last call's per-transition terms and their means are in :attr:`last_terms` and
    :meth:`diagnostics` (one estimator per loss, one thread).

    A batch may carry its next states' neighbours at ``("next", tensor_keys.neighbours)``
    (:class:`~torchrl_hcg.data.NeighbourQuery` writes them at sampling time); they are used
    while the index says they are current and searched for again otherwise.
    :meth:`prefetch` searches and computes the neighbour values of several coming batches
    (a block of gradient steps up to the next target update) in one batched call each.

    Keyword Args:
        gamma: discount factor.
        index: the :class:`~torchrl_hcg.data.ReplayNeighbourIndex`.
        target_values: ``points -> (Q'(s, g, π'(s, g)), Q'(s, g, a) or None)`` with the target
            networks (:data:`TargetValues`), e.g. :class:`TargetQValues` or
            :meth:`HCGDDPGLoss.target_values <torchrl_hcg.objectives.HCGDDPGLoss.target_values>`.
        lipschitz: ``L`` of Eqs. 5 and 6.
        eps2: likelihood threshold ``ε2``; ``None`` (the default) ties it to Eq. 5:
            ``1 / (L·ε1)`` with ``ε1`` the index's radius
            (:func:`~torchrl_hcg.objectives.bounds.tied_eps2`: 0.2 for L = 5, ε1 = 1).
        bound_mode: ``"replace"`` (Eq. 6) or ``"max"`` (the bound may only raise the value);
            see :func:`~torchrl_hcg.objectives.bounds.hcg_next_value`.
        familiarity: ``"threshold"`` (``F <= ε2``, Eq. 6 as written) or ``"lipschitz"`` (Eq. 5
            broken by a neighbour); see :func:`~torchrl_hcg.objectives.bounds.unfamiliar`.
        min_neighbours: the bound applies (and a point counts as valid) only with at least
            this many neighbours.
        use_bound: ``False`` keeps the next value (ablation) while still computing F.
        diagnose_every: with ``use_bound=False``, compute Eq. 6's terms (the neighbour search,
            the neighbours' values, F) on every ``diagnose_every``-th call only, for the
            diagnostics; the other calls return the next value unchanged, and their
            diagnostics are NaN (``hcg/replaced_fraction`` 0), which a ``nanmean`` over a
            cycle skips. The targets are the same for every value (no random number is
            drawn there); ``1`` (the default) computes them on every call. The call count is
            not checkpointed: a resumed run diagnoses other steps (same targets), and a cycle
            with fewer than ``diagnose_every`` steps may log NaN diagnostics. With the bound on
            the terms are needed on every call, so it must be 1.
        bound_values: where Eq. 6's bound is computed: ``"unfamiliar"`` (default) only for the
            next states it can act on, so ``Q'(s^i, g^i, a^i)`` is computed for their neighbours
            alone (one critic row a neighbour instead of two; the targets are the same), or
            ``"all"``, for every next state with neighbours (which also logs ``hcg/bound_gap``
            over all of them, as every run up to tag ``paper-25`` did).
        value_network, clip_min, clip_max, **kwargs: as for :class:`ClippedTD0Estimator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> index = ReplayNeighbourIndex(GoalNormalizer(4, 2), NeighbourIndex(num_clusters=2))
        >>> est = HCGValueEstimator(gamma=0.9, index=index, target_values=lambda td: (None, None))
        >>> td = TensorDict({"next": {"reward": -torch.ones(2, 1), "done": torch.zeros(2, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(2, 1, dtype=torch.bool), "observation": torch.zeros(2, 4),
        ...     "desired_goal": torch.zeros(2, 2), "achieved_goal": torch.zeros(2, 2)}}, [2])
        >>> est.value_estimate(td, next_value=torch.full((2, 1), -2.0)).squeeze(-1)  # empty index: TD(0)
        tensor([-2.8000, -2.8000])
        >>> float(est.diagnostics()["hcg/replaced_fraction"])
        0.0
    """

    @_own_fields
    @dataclass
    class _AcceptedKeys(ClippedTD0Estimator._AcceptedKeys):
        """:class:`ClippedTD0Estimator`'s keys and ``neighbours``: where, under ``"next"``, a
        batch may carry its next states' neighbours (:class:`~torchrl_hcg.data.NeighbourQuery`'s
        ``out_key``)."""

        neighbours: NestedKey = "neighbours"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        gamma: float,
        index: ReplayNeighbourIndex,
        target_values: TargetValues,
        lipschitz: float = 5.0,
        eps2: float | None = None,
        bound_mode: str = "replace",
        familiarity: str = "threshold",
        min_neighbours: int = 1,
        use_bound: bool = True,
        bound_values: str = "unfamiliar",
        diagnose_every: int = 1,
        value_network: TensorDictModule | None = None,
        clip_min: float | None = None,
        clip_max: float | None = 0.0,
        **kwargs,
    ) -> None:
        super().__init__(gamma=gamma, value_network=value_network, clip_min=clip_min, clip_max=clip_max, **kwargs)
        if lipschitz < 0:
            raise ValueError(f"lipschitz (L) must be >= 0, got {lipschitz}.")
        if eps2 is None:
            radius = getattr(getattr(index, "index", None), "radius", None)
            if radius is None:
                raise ValueError("eps2=None ties eps2 to 1/(L*eps1) with eps1 the index's radius "
                                 f"(index.index.radius), which {type(index).__name__} does not have; give eps2.")
            eps2 = tied_eps2(lipschitz, radius)
        if eps2 < 0:
            raise ValueError(f"eps2 must be >= 0, got {eps2}.")
        if familiarity not in FAMILIARITY_RULES:
            raise ValueError(f"familiarity must be one of {list(FAMILIARITY_RULES)}, got {familiarity!r}.")
        if not isinstance(min_neighbours, int) or isinstance(min_neighbours, bool) or min_neighbours < 1:
            raise ValueError(f"min_neighbours must be an integer >= 1, got {min_neighbours!r}.")
        if not isinstance(diagnose_every, int) or isinstance(diagnose_every, bool) or diagnose_every < 1:
            raise ValueError(f"diagnose_every must be an integer >= 1, got {diagnose_every!r}.")
        if use_bound and diagnose_every != 1:
            raise ValueError(f"diagnose_every={diagnose_every} skips Eq. 6's terms, which the bound needs on "
                             "every call; it is allowed only with use_bound=False (give 1).")
        self.index = index
        self.target_values = target_values
        self.lipschitz = float(lipschitz)
        self.eps2 = float(eps2)
        self.bound_mode = check_bound_mode(bound_mode, "bound_mode")
        self.familiarity = familiarity
        self.min_neighbours = min_neighbours
        self.use_bound = bool(use_bound)
        self.last_terms: dict[str, torch.Tensor] = {}
        self.bound_values = check_bound_values(bound_values)
        self.diagnose_every = diagnose_every
        self._calls = 0  # bootstrap_value calls, for diagnose_every
        self._values_version = -1
        self._values_pi: torch.Tensor | None = None
        self._values_a: torch.Tensor | None = None
        self._values_ok: torch.Tensor | None = None
        self._values_a_ok: torch.Tensor | None = None

    def hcg_settings(self) -> dict:
        """The HCG keyword arguments of this estimator (``index``, ``target_values``, ``lipschitz``,
        ``eps2``, ``bound_mode``, ``familiarity``, ``min_neighbours``, ``use_bound``, ``bound_values``,
        ``diagnose_every``), to rebuild it with another ``gamma`` or clipping."""
        return {
            "index": self.index, "target_values": self.target_values, "lipschitz": self.lipschitz,
            "eps2": self.eps2, "bound_mode": self.bound_mode, "familiarity": self.familiarity,
            "min_neighbours": self.min_neighbours, "use_bound": self.use_bound, "bound_values": self.bound_values,
            "diagnose_every": self.diagnose_every,
        }

    # ------------------------------------------------------------------ cache
    def invalidate_cache(self) -> None:
        """Forget cached neighbour values (the target networks moved)."""
        self._values_version = -1

    @property
    def cached(self) -> torch.Tensor | None:
        """Which indexed points hold a cached ``Q'(s^i, g^i, π'(s^i, g^i))`` (``None`` before the
        first query); :attr:`cached_action` says which also hold ``Q'(s^i, g^i, a^i)``."""
        return self._values_ok

    @property
    def cached_action(self) -> torch.Tensor | None:
        """Which indexed points hold a cached ``Q'(s^i, g^i, a^i)`` (``None`` before the first query)."""
        return self._values_a_ok

    def _reset_cache(self, device: torch.device) -> None:
        m = self.index.num_points
        if (self._values_version == self.index.version and self._values_ok is not None
                and self._values_ok.numel() == m and self._values_ok.device == device):
            return
        # the cache lives where the queries' results do (the learner's device)
        self._values_pi = torch.zeros(m, device=device)
        self._values_a = torch.zeros(m, device=device)
        self._values_ok = torch.zeros(m, dtype=torch.bool, device=device)
        self._values_a_ok = torch.zeros(m, dtype=torch.bool, device=device)
        self._values_version = self.index.version

    @torch.no_grad()
    def neighbour_values(self, idx: torch.Tensor, with_action: bool = True
                         ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Cached ``(Q'(s^i, g^i, π'(s^i, g^i)), Q'(s^i, g^i, a^i))`` of indexed points ``idx``;
        ``with_action=False`` computes and returns only the first (the second is ``None``): one
        critic row a point instead of two."""
        self._reset_cache(idx.device)
        payload = self.index.index.payload
        if with_action:
            need = idx[~self._values_a_ok[idx]].unique()
            if need.numel():  # both values of these points, in one call
                q_pi, q_a = self.target_values(payload[need])
                self._values_pi[need], self._values_a[need] = q_pi, q_a
                self._values_ok[need] = self._values_a_ok[need] = True
        need = idx[~self._values_ok[idx]].unique()
        if need.numel():
            # without the action the target values give Q'(s^i, g^i, π'(s^i, g^i)) alone
            q_pi, _ = self.target_values(payload[need].exclude(getattr(self.index, "action_key", "action")))
            self._values_pi[need] = q_pi
            self._values_ok[need] = True
        return self._values_pi[idx], (self._values_a[idx] if with_action else None)

    # ------------------------------------------------------------------ Eq. 6
    @torch.no_grad()
    def bound_terms(self, next_tensordict: TensorDictBase, q_policy: torch.Tensor) -> dict[str, torch.Tensor]:
        """The per-transition terms of Eq. 6 for the next states ``next_tensordict`` ``[B]``
        whose value is ``q_policy`` ``[B]``: ``value`` (the bootstrap value used),
        ``q_policy``, ``replaced`` (``value`` comes from the bound), ``has_neighbours``, ``F``
        (Eq. 4), ``bound`` (Eq. 6's second case; ``-inf`` where it was not computed, see
        ``bound_values``), ``unfamiliar`` and the neighbours' ``mask`` ``[B, n]``."""
        if self.index.is_empty:
            none = torch.zeros(q_policy.shape, dtype=torch.bool, device=q_policy.device)
            return {"value": q_policy, "q_policy": q_policy, "replaced": none, "has_neighbours": none,
                    "F": torch.full_like(q_policy, float("inf")), "bound": torch.full_like(q_policy, float("-inf")),
                    "mask": none.unsqueeze(-1)}
        nb = self._neighbours(next_tensordict)
        mask, ids, dist = nb["mask"], nb["index"], nb["distance"]
        every = self.bound_values == "all"
        q_nb_pi = torch.zeros(mask.shape, device=q_policy.device)
        q_nb_a = torch.zeros(mask.shape, device=q_policy.device)
        if mask.any():
            q_pi, q_a = self.neighbour_values(ids[mask], with_action=every)
            q_nb_pi[mask] = q_pi
            if every:
                q_nb_a[mask] = q_a
        has_nb = mask.any(-1)
        F = likelihood(q_policy, q_nb_pi, mask)
        flagged = self._unfamiliar(q_policy, q_nb_pi, dist, mask, F)
        # the bound acts only where a next state is unfamiliar: by default Q'(s^i, g^i, a^i) is
        # computed for those neighbours alone (the values are the same; -inf elsewhere)
        bound_mask = mask if every else mask & flagged.unsqueeze(-1)
        if not every and bound_mask.any():
            q_nb_a[bound_mask] = self.neighbour_values(ids[bound_mask])[1]
        bound = lipschitz_bound(q_nb_a, dist, bound_mask, self.lipschitz)
        value, replaced = hcg_next_value(q_policy, F, bound, has_nb, self.eps2, self.bound_mode,
                                         unfamiliar_mask=flagged)
        if not self.use_bound:
            value, replaced = q_policy, torch.zeros_like(replaced)
        return {"value": value, "q_policy": q_policy, "replaced": replaced, "has_neighbours": has_nb,
                "F": F, "bound": bound, "mask": mask, "unfamiliar": flagged}

    def _neighbours(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        """The neighbours the batch carries when they are current, else a new search."""
        carried = next_tensordict.get(self.tensor_keys.neighbours, None)
        if carried is not None and self.index.is_current(carried):
            return carried
        return self.index.query(next_tensordict, gather=False)

    @torch.no_grad()
    def prefetch(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Prepares the Eq. 6 terms of the transitions ``tensordict`` (e.g. the next few
        gradient steps' batches, ``[k * B]``) in one batched call each: the neighbours of
        their next states (kept if the batch carries current ones, else searched and written
        at ``("next", tensor_keys.neighbours)``) and the cached target values
        ``Q'(s^i, g^i, π'(s^i, g^i))`` of all of them (also ``Q'(s^i, g^i, a^i)`` with
        ``bound_values="all"``). The values stay valid until the target networks move
        (:meth:`invalidate_cache`), so prefetch no further than the next target update.
        The steps then take their neighbours from the batch and their values from the cache:
        the same neighbours and the same values up to rounding (one matrix product of
        ``k * B`` rows instead of ``k`` of ``B``). Returns ``tensordict``."""
        if self.index.is_empty or self._skips_terms():
            return tensordict
        nxt = tensordict.get("next")
        key = self.tensor_keys.neighbours
        carried = nxt.get(key, None)
        if carried is None or not self.index.is_current(carried):
            carried = self.index.stamped_query(nxt)
            nxt.set(key, carried)  # the batch's own "next" sub-tensordict
        mask = carried.get("mask")
        if mask.any():
            self.neighbour_values(carried.get("index")[mask], with_action=self.bound_values == "all")
        return tensordict

    def _skips_terms(self) -> bool:
        return not self.use_bound and self.diagnose_every > 1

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
    def bootstrap_value(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        """Eq. 6 applied to the next value ``[*B, 1]`` of the transitions ``tensordict``
        (with ``use_bound=False``, the next value itself; the terms every ``diagnose_every``-th call)."""
        call, self._calls = self._calls, self._calls + 1
        if self._skips_terms() and call % self.diagnose_every:
            q = next_value.squeeze(-1)
            self.last_terms = {"value": q, "q_policy": q, "replaced": torch.zeros(q.shape, dtype=torch.bool,
                                                                               device=q.device), "skipped": True}
            return next_value
        terms = self.bound_terms(tensordict.get("next"), next_value.squeeze(-1))
        self.last_terms = terms
        return terms["value"].reshape(next_value.shape)

    def diagnostics(self, terms: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Means of the Eq. 6 terms of the last call (or of ``terms``): ``hcg/replaced_fraction``
        (share of bound-replaced targets), ``hcg/neighbour_fraction``, and with a non-empty
        index ``hcg/mean_neighbours``, ``hcg/mean_F``, ``hcg/unfamiliar_fraction``,
        ``hcg/unfamiliar_bound_gap`` (bound minus next value over the unfamiliar next states
        with neighbours, those the bound acts on; NaN where there is none) and, with
        ``bound_values="all"``, ``hcg/bound_gap`` (the same over every next state with
        neighbours)."""
        terms = self.last_terms if terms is None else terms
        if not terms:
            return {}
        if terms.get("skipped", False) and not self.index.is_empty:  # the keys of a computed call, NaN
            nan = torch.full((), float("nan"), device=terms["value"].device)
            keys = ["hcg/neighbour_fraction", "hcg/mean_neighbours", "hcg/mean_F", "hcg/unfamiliar_fraction",
                    "hcg/unfamiliar_bound_gap"] + (["hcg/bound_gap"] if self.bound_values == "all" else [])
            return {"hcg/replaced_fraction": torch.zeros((), device=nan.device), **{k: nan for k in keys}}
        if "unfamiliar" not in terms:  # the index was empty (or, with diagnose_every, is)
            zero = torch.zeros((), device=terms["value"].device)
            return {"hcg/replaced_fraction": zero, "hcg/neighbour_fraction": zero}
        q_policy, F, bound, has_nb, mask = (terms[k] for k in ("q_policy", "F", "bound", "has_neighbours", "mask"))
        flagged = terms["unfamiliar"] & has_nb
        finite_F = F[has_nb & torch.isfinite(F)]
        nan = torch.full((), float("nan"), device=F.device)
        return {
            "hcg/replaced_fraction": terms["replaced"].float().mean(),
            "hcg/neighbour_fraction": has_nb.float().mean(),
            "hcg/mean_neighbours": mask.sum(-1).float().mean(),
            "hcg/mean_F": finite_F.mean() if finite_F.numel() else nan,
            "hcg/unfamiliar_fraction": terms["unfamiliar"].float().mean(),
            "hcg/unfamiliar_bound_gap": (bound - q_policy)[flagged].mean() if flagged.any() else nan,
            **({"hcg/bound_gap": (bound - q_policy)[has_nb].mean() if has_nb.any() else nan}
               if self.bound_values == "all" else {}),
        }

    @torch.no_grad()
    def validity(self, points: TensorDictBase, exclude: torch.Tensor | None = None) -> torch.Tensor:
        """Familiar (``F > ε2``, Eq. 4, or Eq. 5 unbroken with ``familiarity="lipschitz"``)
        augmented states ``points`` with at least ``min_neighbours`` indexed neighbours;
        points without neighbours are not valid (their visitation is unexplored)."""
        q_self, _ = self.target_values(points)
        nb = self.index.query(points, exclude=exclude, gather=False)
        mask = nb["mask"]
        q_nb = torch.zeros(mask.shape, device=q_self.device)
        if mask.any():
            q_nb[mask], _ = self.neighbour_values(nb["index"][mask], with_action=False)
        F = likelihood(q_self, q_nb, mask)
        flagged = self._unfamiliar(q_self, q_nb, nb["distance"], mask, F)
        return (mask.sum(-1) >= self.min_neighbours) & ~flagged


class TargetQValues:
    """:data:`TargetValues` of an actor and a Q network under given (target) parameters.

    ``(Q'(s, π'(s)), Q'(s, a))`` of a batch of points, the action read at ``action_key``.
    ``qvalue_params`` with a leading ensemble dimension (``TD3Loss``'s twin critics) give
    the minimum over the ensemble, as TD3's target does. Parameters are read at each call,
    so in-place target updates (``SoftUpdate``) are seen.

    Args:
        actor_network, qvalue_network: the modules (``TensorDictModule``).
        actor_params, qvalue_params: their (target) parameters, e.g. a TorchRL loss's
            ``target_actor_network_params`` and ``target_qvalue_network_params``.

    Keyword Args:
        action_key: the action entry (actor output, critic input).
        value_key: the critic's output entry.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.modules import make_goal_actor_critic
        >>> actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
        >>> values = TargetQValues(actor, critic, TensorDict.from_module(actor), TensorDict.from_module(critic))
        >>> pts = TensorDict({"observation": torch.zeros(3, 4), "desired_goal": torch.zeros(3, 2),
        ...     "achieved_goal": torch.zeros(3, 2), "action": torch.zeros(3, 2)}, [3])
        >>> [v.shape for v in values(pts)]
        [torch.Size([3]), torch.Size([3])]
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        actor_params: TensorDictBase,
        qvalue_params: TensorDictBase,
        *,
        action_key: NestedKey = "action",
        value_key: NestedKey = "state_action_value",
    ) -> None:
        self.actor_network = actor_network
        self.qvalue_network = qvalue_network
        self.actor_params = actor_params
        self.qvalue_params = qvalue_params
        self.action_key = action_key
        self.value_key = value_key

    def _q(self, td: TensorDictBase) -> torch.Tensor:
        members = [self.qvalue_params[i] for i in range(self.qvalue_params.shape[0])] if self.qvalue_params.ndim \
            else [self.qvalue_params]
        qs = []
        for params in members:
            with params.to_module(self.qvalue_network):
                qs.append(self.qvalue_network(td.copy()).get(self.value_key).squeeze(-1))
        return torch.stack(qs).amin(0)

    @torch.no_grad()
    def __call__(self, points: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        keys = set(self.actor_network.in_keys) | set(self.qvalue_network.in_keys)
        td = points.select(*keys, strict=False)
        action = td.get(self.action_key, None)
        with self.actor_params.to_module(self.actor_network):
            pi = self.actor_network(td.copy()).get(self.action_key)
        q_pi = self._q(td.copy().set(self.action_key, pi))
        q_a = None if action is None else self._q(td)
        return q_pi, q_a
