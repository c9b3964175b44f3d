"""DDPG with the HCG value target of Eqs. 4 to 6."""
from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_hcg.objectives.ddpg import GoalDDPGLoss
from torchrl_hcg.objectives.value import HCGValueEstimator

if TYPE_CHECKING:  # for annotations only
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


def resolve_neighbour_dtype(name: str, device: torch.device | str = "cpu") -> torch.dtype:
    """The dtype of the neighbours' forward passes for a config value.

    ``"auto"`` is, for a cpu learner, bf16 where :func:`native_bf16` holds and fp32
    elsewhere, and fp32 for a GPU learner (``"bfloat16"`` asks for bf16 there);
    ``"bfloat16"`` and ``"float32"`` are taken as they are.

    Examples:
        >>> resolve_neighbour_dtype("float32")
        torch.float32
        >>> resolve_neighbour_dtype("auto") in (torch.float32, torch.bfloat16)
        True
        >>> resolve_neighbour_dtype("auto", device="cuda")
        torch.float32
    """
    if name not in NEIGHBOUR_DTYPES:
        raise ValueError(f"neighbour_dtype={name!r} is unknown; expected one of {list(NEIGHBOUR_DTYPES)}.")
    if name == "auto" and torch.device(device).type != "cpu":
        return torch.float32
    if name == "auto":
        return torch.bfloat16 if native_bf16() else torch.float32
    return {"bfloat16": torch.bfloat16, "float32": torch.float32}[name]


class HCGDDPGLoss(GoalDDPGLoss):
    """:class:`~torchrl_hcg.objectives.GoalDDPGLoss` whose value estimator is Eq. 6
    (:class:`~torchrl_hcg.objectives.value.HCGValueEstimator`).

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
    cycle: the estimator caches them per indexed point and recomputes them after
    :meth:`invalidate_cache` (call it after each target update; the trainer's
    :class:`~torchrl_hcg.trainers.HCGHook` and :class:`~torchrl_hcg.data.HCGUpdater` do) or an
    index rebuild. The HCG settings (``index``, ``lipschitz``, ``eps2``, ``bound_mode``,
    ``familiarity``, ``min_neighbours``, ``use_bound``, ``bound_values``) are the estimator's; the loss reads
    and writes them there. ``make_value_estimator(gamma=...)`` rebuilds it with the same
    settings; another estimator type makes the loss a plain DDPG loss.

    Args:
        actor_network, value_network: as for :class:`~torchrl_hcg.objectives.GoalDDPGLoss`.
        index: the :class:`~torchrl_hcg.data.ReplayNeighbourIndex`.

    Keyword Args:
        lipschitz: ``L`` of Eqs. 5 and 6.
        eps2: likelihood threshold ``ε2``; ``None`` (the default): ``1 / (L·ε1)``, tied to
            Eq. 5 with ``ε1`` the index's radius (:func:`~torchrl_hcg.objectives.bounds.tied_eps2`).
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
        diagnose_every: with ``use_bound=False``, F and the other Eq. 6 terms are computed
            (and logged) on every ``diagnose_every``-th step only; the targets are the same
            (see :class:`~torchrl_hcg.objectives.value.HCGValueEstimator`).
        bound_values: ``"unfamiliar"`` (default) computes the bound only for the next states it
            can act on, ``"all"`` for every next state with neighbours (the same targets; see
            :class:`~torchrl_hcg.objectives.value.HCGValueEstimator`).
        neighbour_dtype: ``torch.bfloat16`` runs the neighbours' forward passes under
            autocast on the networks' device (see ``benchmarks/hcg_overhead.py`` for its error
            against fp32); on a CPU it pays only with native bf16, which
            :func:`resolve_neighbour_dtype` ``("auto")`` checks.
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
        >>> type(loss.value_estimator).__name__
        'HCGValueEstimator'
    """

    default_value_estimator = HCGValueEstimator

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        index: ReplayNeighbourIndex,
        *,
        lipschitz: float = 5.0,
        eps2: float | None = None,
        bound_mode: str = "replace",
        familiarity: str = "threshold",
        min_neighbours: int = 1,
        use_bound: bool = True,
        bound_values: str = "unfamiliar",
        diagnose_every: int = 1,
        neighbour_dtype: torch.dtype = torch.float32,
        **kwargs,
    ) -> None:
        if neighbour_dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"neighbour_dtype must be torch.float32 or torch.bfloat16, got {neighbour_dtype}.")
        self._hcg_init = {"index": index, "lipschitz": lipschitz, "eps2": eps2, "bound_mode": bound_mode,
                          "familiarity": familiarity, "min_neighbours": min_neighbours, "use_bound": use_bound,
                          "bound_values": bound_values, "diagnose_every": diagnose_every}
        super().__init__(actor_network, value_network, **kwargs)
        self.neighbour_dtype = neighbour_dtype

    def __setattr__(self, name: str, value) -> None:
        if name in HCG_SETTINGS:  # kept on the estimator (a TypeError if it is not an HCGValueEstimator)
            setattr(self.hcg_estimator, name, value)
            return
        super().__setattr__(name, value)

    def _value_estimator_kwargs(self, value_type: type) -> dict:
        kwargs = super()._value_estimator_kwargs(value_type)
        if issubclass(value_type, HCGValueEstimator):
            current = self._value_estimator
            settings = current.hcg_settings() if isinstance(current, HCGValueEstimator) else dict(self._hcg_init)
            kwargs.update(settings, target_values=self.target_values)
        return kwargs

    @property
    def hcg_estimator(self) -> HCGValueEstimator:
        """The Eq. 6 value estimator (raises if :meth:`make_value_estimator` replaced it by another)."""
        estimator = self.value_estimator
        if not isinstance(estimator, HCGValueEstimator):
            raise TypeError(f"The loss's value estimator is a {type(estimator).__name__}, not an HCGValueEstimator: "
                            "call make_value_estimator() to restore it.")
        return estimator

    # ------------------------------------------------------------------ cache
    def invalidate_cache(self) -> None:
        """Forget cached neighbour values (the target networks moved)."""
        estimator = self.value_estimator
        if isinstance(estimator, HCGValueEstimator):
            estimator.invalidate_cache()

    def _autocast(self):
        if self.neighbour_dtype is torch.bfloat16:
            return torch.autocast(self._amp_device, dtype=torch.bfloat16)  # the networks' device type
        return contextlib.nullcontext()

    @torch.no_grad()
    def target_values(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(Q'(s, g, π'(s, g)), Q'(s, g, a))`` of the points in ``td`` with the target
        networks, in one batched critic call; the second is ``None`` if ``td`` has no action.
        The estimator's ``target_values``."""
        action_key = self.tensor_keys.action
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

    def neighbour_values(self, idx: torch.Tensor, with_action: bool = True
                         ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Cached ``(Q'(s^i, g^i, π'(s^i, g^i)), Q'(s^i, g^i, a^i))`` of indexed points ``idx``
        (``with_action=False``: the first alone, the second ``None``)."""
        return self.hcg_estimator.neighbour_values(idx, with_action=with_action)

    def prefetch(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Searches the neighbours of the next states of several coming batches and computes
        their target values in one batched call each (:meth:`HCGValueEstimator.prefetch
        <torchrl_hcg.objectives.value.HCGValueEstimator.prefetch>`); the trainer calls it on
        its block of batches up to the next target update (``optim.sample_block``). A no-op
        when :meth:`make_value_estimator` replaced the Eq. 6 estimator."""
        estimator = self.value_estimator
        return estimator.prefetch(tensordict) if isinstance(estimator, HCGValueEstimator) else tensordict

    # ------------------------------------------------------------------ Eq. 6
    @torch.no_grad()
    def bound_terms(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """The per-transition terms of Eq. 6 for the next states of ``tensordict`` ``[B]``
        (see :meth:`HCGValueEstimator.bound_terms
        <torchrl_hcg.objectives.value.HCGValueEstimator.bound_terms>`), to see which
        transitions the bound acts on."""
        nxt = tensordict.get("next")
        return self.hcg_estimator.bound_terms(nxt, self._target_actor_value(nxt))

    def validity(self, points: TensorDictBase, exclude: torch.Tensor | None = None) -> torch.Tensor:
        """Familiar (``F > ε2``, Eq. 4, or Eq. 5 unbroken with ``familiarity="lipschitz"``)
        augmented states ``points`` with at least ``min_neighbours`` indexed neighbours;
        points without neighbours are not valid (their visitation is unexplored)."""
        return self.hcg_estimator.validity(points, exclude=exclude)


#: the HCG settings the loss keeps on its estimator
HCG_SETTINGS = ("index", "lipschitz", "eps2", "bound_mode", "familiarity", "min_neighbours", "use_bound",
                "bound_values", "diagnose_every")


def _estimator_setting(name: str) -> property:
    return property(lambda self: getattr(self.hcg_estimator, name), doc=f"The estimator's ``{name}``.")


for _name in HCG_SETTINGS:
    setattr(HCGDDPGLoss, _name, _estimator_setting(_name))
del _name
