"""DDPG loss of baselines HER on top of TorchRL's :class:`~torchrl.objectives.DDPGLoss`."""
from __future__ import annotations

import math
from copy import deepcopy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import DDPGLoss, ValueEstimators
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_hcg.objectives.value import ClippedTD0Estimator

#: values of ``reduction``, as TorchRL's losses take them
REDUCTIONS = ("mean", "sum", "none")

#: values of the ``optim.precision`` config field
PRECISIONS = ("fp32", "bf16", "auto")


def resolve_precision(name: str, device: torch.device | str = "cpu") -> torch.dtype:
    """The matmul dtype of the update for an ``optim.precision`` value: ``"fp32"``,
    ``"bf16"``, or ``"auto"`` (for a cpu learner, bf16 where the CPU has native bf16, i.e. AMX
    or AVX-512-BF16 (:func:`~torchrl_hcg.objectives.hcg.native_bf16`), fp32 elsewhere; for a
    GPU learner fp32: bf16 on a GPU is asked for with ``"bf16"``).

    Examples:
        >>> resolve_precision("fp32"), resolve_precision("bf16")
        (torch.float32, torch.bfloat16)
        >>> resolve_precision("auto", device="cuda")
        torch.float32
    """
    if name not in PRECISIONS:
        raise ValueError(f"precision={name!r} is unknown; expected one of {list(PRECISIONS)}.")
    if name == "auto" and torch.device(device).type != "cpu":
        return torch.float32
    if name == "auto":
        from torchrl_hcg.objectives.hcg import native_bf16  # hcg imports this module

        return torch.bfloat16 if native_bf16() else torch.float32
    return {"fp32": torch.float32, "bf16": torch.bfloat16}[name]


class GoalDDPGLoss(DDPGLoss):
    """TorchRL's DDPG loss with the three changes baselines HER makes.

    * The value target is a TorchRL value estimator, by default
      :class:`~torchrl_hcg.objectives.value.ClippedTD0Estimator`: ``y = r + γ·Q'(s', π'(s'))``
      from the *target* actor and critic, clipped to ``[-1/(1-γ), 0]`` (``clip_return``; the
      return of a −1/0 sparse reward lies there). :meth:`make_value_estimator` replaces it
      (any TorchRL estimator taking ``next_value``: TD(0), TD(1), TD(λ), or an instance); the
      loss hands it ``Q'(s', π'(s'))`` computed with its target networks.
    * The actor loss adds ``action_l2 · mean((π(s)/max_action)²)``.
    * Buffers of the networks (the normaliser statistics) are shared by the online and
      target networks: only parameters are polyak-averaged, as baselines uses one set of
      ``o_stats``/``g_stats`` for both. (TorchRL would otherwise clone buffers into frozen
      target copies, since its target updaters skip tensors without gradients.)

    As TorchRL's ``DDPGLoss``, it writes the per-sample squared TD error into the batch at
    ``tensor_keys.priority`` (so ``rb.update_tensordict_priority(batch)`` feeds a
    :class:`~torchrl.data.PrioritizedSampler`), weights the losses by
    ``tensor_keys.priority_weight`` when the batch has it (``use_prioritized_weights``), and
    reduces them by ``reduction``. Every key is in ``tensor_keys`` (:meth:`set_keys`); the
    next state is TorchRL's ``"next"`` sub-tensordict.

    Args:
        actor_network: reads the observation keys, writes ``action``.
        value_network: reads the observation keys and ``action``, writes ``state_action_value``.

    Keyword Args:
        gamma: discount (baselines ``1 - 1/T`` = 0.98 for T = 50).
        action_l2: weight of the action penalty (baselines 1.0).
        max_action: action bound used to scale the penalty.
        clip_return: clip targets to ``[-1/(1-γ), 0]`` if True.
        loss_function: ``"l2"``, ``"l1"`` or ``"smooth_l1"`` (the value loss).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per-sample losses ``[B]``).
        use_prioritized_weights: ``"auto"`` (default: weight by ``priority_weight`` when the
            batch has it), ``True`` or ``False``.
        matmul_dtype: ``torch.float32`` (default) or ``torch.bfloat16``: the dtype of the
            networks' matrix products (see :meth:`set_precision`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.modules import make_goal_actor_critic
        >>> actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(16,))
        >>> loss = GoalDDPGLoss(actor, critic, gamma=0.9)
        >>> obs = {"observation": torch.zeros(3, 4), "desired_goal": torch.zeros(3, 2),
        ...        "achieved_goal": torch.zeros(3, 2)}
        >>> td = TensorDict({**obs, "action": torch.zeros(3, 2), "next": {**obs,
        ...     "reward": -torch.ones(3, 1), "done": torch.zeros(3, 1, dtype=torch.bool),
        ...     "terminated": torch.zeros(3, 1, dtype=torch.bool)}}, [3])
        >>> out = loss(td)
        >>> bool((out["target_value"] <= 0).all() and (out["target_value"] >= -10).all())
        True
        >>> td["td_error"].shape  # per-sample priorities for a PrioritizedSampler
        torch.Size([3])
        >>> type(loss.value_estimator).__name__, loss.target_bounds
        ('ClippedTD0Estimator', (-10.000000000000002, 0.0))
    """

    @dataclass
    class _AcceptedKeys(DDPGLoss._AcceptedKeys):
        """TorchRL's ``DDPGLoss`` keys (``state_action_value``, ``priority``, ``reward``,
        ``done``, ``terminated``, ``priority_weight``) and ``action``, the actor's output
        entry that the critic reads (default ``"action"``)."""

        action: NestedKey = "action"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    #: what :meth:`make_value_estimator` builds when no type is given
    default_value_estimator = ClippedTD0Estimator

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        gamma: float = 0.98,
        action_l2: float = 1.0,
        max_action: float = 1.0,
        clip_return: bool = True,
        loss_function: str = "l2",
        reduction: str = "mean",
        use_prioritized_weights: str | bool = "auto",
        matmul_dtype: torch.dtype = torch.float32,
    ) -> None:
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}.")
        if action_l2 < 0:
            raise ValueError(f"action_l2 must be >= 0, got {action_l2}.")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {list(REDUCTIONS)}, got {reduction!r}.")
        super().__init__(actor_network, value_network, delay_actor=True, delay_value=True, loss_function=loss_function,
                         reduction=reduction, use_prioritized_weights=use_prioritized_weights)
        self.gamma = float(gamma)
        self.action_l2 = action_l2
        self.max_action = max_action
        self.clip_return = clip_return
        self.make_value_estimator()
        self._share_buffers_with_targets()
        self._bind_fast_path()
        self._compiled: dict[str, torch.nn.Module] = {}
        self.set_precision(matmul_dtype)

    # ------------------------------------------------------------------ value estimator
    def _value_estimator_kwargs(self, value_type: type) -> dict:
        """Defaults of :meth:`make_value_estimator` for a ``ClippedTD0Estimator`` (sub)class: the
        loss's ``gamma`` and clipping, and the networks' device for the estimator's buffers."""
        device = next(iter(self.actor_network_params.values(True, True))).device
        kwargs: dict = {"gamma": self.gamma, "device": device}
        if not self.clip_return:
            kwargs.update(clip_min=-math.inf, clip_max=math.inf)
        return kwargs

    def make_value_estimator(self, value_type: ValueEstimators | type | ValueEstimatorBase | None = None,
                             **hyperparams) -> GoalDDPGLoss:
        """Sets the value estimator the loss's target comes from.

        ``value_type`` is as for TorchRL's losses: a :class:`~torchrl.objectives.ValueEstimators`
        member (``TD0``, ``TD1``, ``TDLambda``: TorchRL's, unclipped), a
        :class:`~torchrl.objectives.value.ValueEstimatorBase` instance, or a subclass built with
        ``hyperparams``. ``None`` builds :attr:`default_value_estimator`. A
        :class:`~torchrl_hcg.objectives.value.ClippedTD0Estimator` (sub)class gets the loss's
        ``gamma`` and clipping (``clip_return``) unless ``hyperparams`` set them; a new
        ``gamma`` becomes the loss's. The loss's ``reward``/``done``/``terminated`` keys are
        forwarded to the estimator.

        Examples:
            >>> from torchrl.objectives import ValueEstimators
            >>> from torchrl_hcg.modules import make_goal_actor_critic
            >>> loss = GoalDDPGLoss(*make_goal_actor_critic(4, 2, 2, hidden=(8,))[:2], gamma=0.9)
            >>> loss.make_value_estimator(gamma=0.5).target_bounds  # clipped TD(0), the new γ
            (-2.0, 0.0)
            >>> type(loss.make_value_estimator(ValueEstimators.TD0).value_estimator).__name__
            'TD0Estimator'
        """
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, type) and issubclass(value_type, ClippedTD0Estimator):
            hyperparams = {**self._value_estimator_kwargs(value_type), **hyperparams}
        if "gamma" in hyperparams:
            self.gamma = float(hyperparams["gamma"])
        elif isinstance(value_type, ValueEstimatorBase) and hasattr(value_type, "gamma"):
            self.gamma = float(value_type.gamma)
        super().make_value_estimator(value_type, **hyperparams)
        self._forward_value_estimator_keys()
        return self

    @property
    def target_bounds(self) -> tuple[float, float]:
        """The clipping interval of the estimator's targets (``(-inf, inf)`` if it clips none)."""
        return getattr(self.value_estimator, "bounds", (-math.inf, math.inf))

    # ------------------------------------------------------------------ precision / compile
    def set_precision(self, matmul_dtype: torch.dtype) -> None:
        """Runs every network call of the loss (online and target) in ``matmul_dtype``.

        ``torch.bfloat16`` wraps each call in ``torch.autocast`` (the linear layers'
        matrix products in bf16 with fp32 accumulation; the normaliser and the
        parameters stay fp32, so the optimisers update fp32 master weights) and casts its
        output back to fp32, so targets, clipping, losses and metrics are fp32. It pays
        only on a CPU with native bf16 (AMX, AVX-512-BF16; see
        :func:`torchrl_hcg.objectives.hcg.native_bf16`). ``torch.float32`` (default)
        leaves the calls exactly as they are.
        """
        if matmul_dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"matmul_dtype must be torch.float32 or torch.bfloat16, got {matmul_dtype}.")
        self.matmul_dtype = matmul_dtype

    @property
    def _amp_device(self) -> str:
        """The device type of the networks' parameters (where autocast applies), read at each
        call: a loss moved with ``.to(device)`` autocasts there."""
        return next(iter(self.actor_network_params.values(True, True))).device.type

    def compile_networks(self, **compile_kwargs) -> None:
        """Calls the networks through ``torch.compile`` wrappers (forward and, through
        AOTAutograd, backward; they share the modules' parameters). The modules themselves
        stay eager, so the collector's policy is unaffected. Fast path only."""
        if not self._fast:
            raise RuntimeError("compile_networks needs the fast path (single-output TensorDictModules).")
        for which in ("actor", "value", "target_actor", "target_value", "detached_value"):
            self._compiled[which] = torch.compile(self._net(which).module, **compile_kwargs)

    def _share_buffers_with_targets(self) -> None:
        for name in ("actor_network", "value_network"):
            source = getattr(self, f"{name}_params")
            target = getattr(self, f"target_{name}_params")
            for key, value in source.items(True, True):
                if not value.requires_grad:  # buffers (normaliser statistics): the same tensor
                    target.set(key, value)
        self._erase_cache()

    def _bind_fast_path(self) -> None:
        """Module copies permanently bound to the target / detached parameter tensors.

        TorchRL swaps parameters into one module per call (``to_module``); with five
        network calls per update that bookkeeping costs about a third of a CPU update.
        The copies share storage with the loss's parameters (SoftUpdate's in-place lerp
        and the optimisers' steps are seen at once), so results are identical. They are
        kept in a plain dict, not registered as submodules (their tensors are the loss's).
        """
        fast = all(
            isinstance(m, TensorDictModule) and len(m.out_keys) == 1 and not isinstance(m.module, TensorDictModule)
            for m in (self.actor_network, self.value_network)
        )
        self._fast = fast
        self._copies: dict[str, TensorDictModule] = {}
        if not fast:
            return
        for name, params in (
            ("target_actor", self.target_actor_network_params),
            ("target_value", self.target_value_network_params),
            ("detached_value", self.value_network_params.detach()),
        ):
            src = self.actor_network if name == "target_actor" else self.value_network
            copy = deepcopy(src)
            params.to_module(copy)
            for p in copy.parameters():
                p.requires_grad_(False)
            self._copies[name] = copy

    def _net(self, which: str) -> TensorDictModule:
        return {"actor": self.actor_network, "value": self.value_network}.get(which) or self._copies[which]

    def call_net(self, which: str, td: TensorDictBase, **overrides: torch.Tensor) -> torch.Tensor:
        """Calls ``actor``/``value``/``target_actor``/``target_value``/``detached_value`` on
        the tensors of ``td`` (entries in ``overrides`` replace keys) and returns its output
        (in fp32; under bf16 precision the call runs under autocast, see :meth:`set_precision`)."""
        if self.matmul_dtype is torch.bfloat16:
            with torch.autocast(self._amp_device, dtype=torch.bfloat16):
                out = self._call_net(which, td, overrides)
            return out.float()
        return self._call_net(which, td, overrides)

    def _call_net(self, which: str, td: TensorDictBase, overrides: dict) -> torch.Tensor:
        net = self._net(which) if self._fast else None
        if net is None:  # generic TorchRL path
            actor = "actor" in which
            module = self.actor_network if actor else self.value_network
            params = {
                "actor": self.actor_network_params,
                "value": self.value_network_params,
                "target_actor": self.target_actor_network_params,
                "target_value": self.target_value_network_params,
                "detached_value": self.value_network_params.detach(),
            }[which]
            sub = td.select(*module.in_keys, strict=False).clone(False)
            for k, v in overrides.items():
                sub.set(k, v)
            with params.to_module(module, preserve_module_state=False):
                return module(sub).get(self.tensor_keys.action if actor else self.tensor_keys.state_action_value)
        args = [overrides[k] if k in overrides else td.get(k) for k in net.in_keys]
        return self._compiled.get(which, net.module)(*args)

    # ------------------------------------------------------------------ targets
    def _target_actor_value(self, next_td: TensorDictBase) -> torch.Tensor:
        """Q'(s', π'(s')) with the target networks, shape [B]."""
        action = self.call_net("target_actor", next_td)
        return self.call_net("target_value", next_td, **{self.tensor_keys.action: action}).squeeze(-1)

    def _estimator_diagnostics(self) -> dict:
        diagnostics = getattr(self.value_estimator, "diagnostics", None)
        return diagnostics() if diagnostics is not None else {}

    @torch.no_grad()
    def next_state_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The bootstrap value V(s_{t+1}) of each transition, shape [B], and the estimator's
        diagnostics: ``Q'(s', π'(s'))`` through the estimator's ``bootstrap_value`` (Eq. 6 for
        :class:`~torchrl_hcg.objectives.value.HCGValueEstimator`)."""
        next_value = self._target_actor_value(tensordict.get("next")).unsqueeze(-1)
        bootstrap = getattr(self.value_estimator, "bootstrap_value", None)
        if bootstrap is not None:
            next_value = bootstrap(tensordict, next_value)
        return next_value.squeeze(-1), self._estimator_diagnostics()

    @torch.no_grad()
    def value_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The value estimator's target for each transition, shape [B], and its diagnostics;
        by default ``clip(r + γ·(1 - terminated)·Q'(s', π'(s')), -1/(1-γ), 0)``."""
        next_value = self._target_actor_value(tensordict.get("next")).unsqueeze(-1)
        target = self.value_estimator.value_estimate(tensordict, next_value=next_value).squeeze(-1)
        return target, self._estimator_diagnostics()

    # ------------------------------------------------------------------ losses
    def _unweighted_mean(self, tensordict: TensorDictBase, weights: torch.Tensor | None) -> bool:
        """``reduction="mean"`` with no priority weights and no loss mask in ``tensordict``."""
        return (
            self.reduction == "mean"
            and weights is None
            and all(tensordict.get(key, None) is None for key in self._loss_mask_keys())
        )

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        weights = self._maybe_get_priority_weight(tensordict)
        pred = self.call_net("value", tensordict).squeeze(-1)
        target, info = self.value_target(tensordict)
        loss = distance_loss(pred, target, loss_function=self.loss_function)
        with torch.no_grad():
            error = pred - target
            tensordict.set(self.tensor_keys.priority, error.pow(2), inplace=True)  # as TorchRL's DDPGLoss
            metadata = {
                "pred_value": pred.mean(),
                "pred_value_max": pred.max(),
                "pred_value_min": pred.min(),
                "target_value": target.mean(),
                "target_value_max": target.max(),
                "target_value_min": target.min(),
                "td_error": error.abs().mean(),
                **info,
            }
        return self._reduce_loss(loss, tensordict=tensordict, weights=weights), metadata

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        weights = self._maybe_get_priority_weight(tensordict)
        action = self.call_net("actor", tensordict)
        q = self.call_net("detached_value", tensordict, **{self.tensor_keys.action: action}).squeeze(-1)
        square = (action / self.max_action).square()
        penalty = square.mean()
        if self._unweighted_mean(tensordict, weights):
            # baselines' arithmetic, bit for bit: one mean over the batch, one over every action entry
            loss = self._reduce_loss(-q, tensordict=tensordict) + self.action_l2 * penalty
        else:
            per_sample = -q + self.action_l2 * square.reshape(*q.shape, -1).mean(-1)
            loss = self._reduce_loss(per_sample, tensordict=tensordict, weights=weights)
        return loss, {"actor_q": q.mean().detach(), "action_l2": penalty.detach()}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_value, metadata = self.loss_value(tensordict)
        loss_actor, metadata_actor = self.loss_actor(tensordict)
        metadata.update(metadata_actor)
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **metadata}, batch_size=[])
