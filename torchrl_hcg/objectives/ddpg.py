"""DDPG loss of baselines HER on top of TorchRL's :class:`~torchrl.objectives.DDPGLoss`."""
from __future__ import annotations

from copy import deepcopy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import DDPGLoss, ValueEstimators
from torchrl.objectives.utils import distance_loss

#: values of the ``optim.precision`` config field
PRECISIONS = ("fp32", "bf16", "auto")


def resolve_precision(name: str) -> torch.dtype:
    """The matmul dtype of the update for an ``optim.precision`` value: ``"fp32"``,
    ``"bf16"``, or ``"auto"`` (bf16 where the CPU has native bf16, i.e. AMX or
    AVX-512-BF16 (:func:`~torchrl_hcg.objectives.hcg.native_bf16`), fp32 elsewhere).

    Examples:
        >>> resolve_precision("fp32"), resolve_precision("bf16")
        (torch.float32, torch.bfloat16)
    """
    if name not in PRECISIONS:
        raise ValueError(f"precision={name!r} is unknown; expected one of {list(PRECISIONS)}.")
    if name == "auto":
        from torchrl_hcg.objectives.hcg import native_bf16  # hcg imports this module

        return torch.bfloat16 if native_bf16() else torch.float32
    return {"fp32": torch.float32, "bf16": torch.bfloat16}[name]


class GoalDDPGLoss(DDPGLoss):
    """TorchRL's DDPG loss with the three changes baselines HER makes.

    * Targets ``y = r + γ·Q'(s', π'(s'))`` from the *target* actor and critic are clipped
      to ``[-1/(1-γ), 0]`` (``clip_return``; the return of a −1/0 sparse reward lies there).
    * The actor loss adds ``action_l2 · mean((π(s)/max_action)²)``.
    * Buffers of the networks (the normaliser statistics) are shared by the online and
      target networks: only parameters are polyak-averaged, as baselines uses one set of
      ``o_stats``/``g_stats`` for both. (TorchRL would otherwise clone buffers into frozen
      target copies, since its target updaters skip tensors without gradients.)

    Subclasses change the bootstrap value by overriding :meth:`next_state_value`.

    Args:
        actor_network: reads the observation keys, writes ``action``.
        value_network: reads the observation keys and ``action``, writes ``state_action_value``.

    Keyword Args:
        gamma: discount (baselines ``1 - 1/T`` = 0.98 for T = 50).
        action_l2: weight of the action penalty (baselines 1.0).
        max_action: action bound used to scale the penalty.
        clip_return: clip targets to ``[-1/(1-γ), 0]`` if True.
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
    """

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
        matmul_dtype: torch.dtype = torch.float32,
    ) -> None:
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}.")
        if action_l2 < 0:
            raise ValueError(f"action_l2 must be >= 0, got {action_l2}.")
        super().__init__(actor_network, value_network, delay_actor=True, delay_value=True, loss_function=loss_function)
        self._has_update_associated = {k: True for k in self._has_update_associated}  # updater attached by the caller
        self.gamma = gamma
        self.action_l2 = action_l2
        self.max_action = max_action
        self.clip_return = clip_return
        self.target_bounds = (-1.0 / (1.0 - gamma), 0.0) if clip_return else (-float("inf"), float("inf"))
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self._share_buffers_with_targets()
        self._bind_fast_path()
        self._compiled: dict[str, torch.nn.Module] = {}
        self.set_precision(matmul_dtype)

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
        self.__dict__["matmul_dtype"] = matmul_dtype
        device = next(iter(self.actor_network_params.values(True, True))).device
        self.__dict__["_amp_device"] = device.type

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
                if not value.requires_grad:  # buffers (normaliser statistics)
                    target._param_td.set(key, value)
        self._erase_cache()

    def _bind_fast_path(self) -> None:
        """Module copies permanently bound to the target / detached parameter tensors.

        TorchRL swaps parameters into one module per call (``to_module``); with five
        network calls per update that bookkeeping costs about a third of a CPU update.
        The copies share storage with the loss's parameters (SoftUpdate's in-place lerp
        and the optimisers' steps are seen at once), so results are identical.
        """
        fast = all(
            isinstance(m, TensorDictModule) and len(m.out_keys) == 1 and not isinstance(m.module, TensorDictModule)
            for m in (self.actor_network, self.value_network)
        )
        self._fast = fast
        if not fast:
            return
        copies = {}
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
            copies[name] = copy
        self.__dict__["_copies"] = copies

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
            module = self.actor_network if "actor" in which else self.value_network
            params = {
                "actor": self.actor_network_params,
                "value": self.value_network_params,
                "target_actor": self.target_actor_network_params,
                "target_value": self.target_value_network_params,
                "detached_value": self._cached_detached_value_params,
            }[which]
            sub = td.select(*module.in_keys, strict=False).clone(False)
            for k, v in overrides.items():
                sub.set(k, v)
            with params.to_module(module, preserve_module_state=False):
                return module(sub).get(module.out_keys[0])
        args = [overrides[k] if k in overrides else td.get(k) for k in net.in_keys]
        return self._compiled.get(which, net.module)(*args)

    # ------------------------------------------------------------------ targets
    def _target_actor_value(self, next_td: TensorDictBase) -> torch.Tensor:
        """Q'(s', π'(s')) with the target networks, shape [B]."""
        action_key = self.actor_network.out_keys[0]
        action = self.call_net("target_actor", next_td)
        return self.call_net("target_value", next_td, **{action_key: action}).squeeze(-1)

    def next_state_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The bootstrap value V(s_{t+1}) of each transition, shape [B], and diagnostics."""
        return self._target_actor_value(tensordict.get("next")), {}

    @torch.no_grad()
    def value_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``clip(r + γ·(1 - terminated)·V(s'), -1/(1-γ), 0)``, shape [B]."""
        next_value, info = self.next_state_value(tensordict)
        reward = tensordict.get(("next", self.tensor_keys.reward)).reshape(next_value.shape)
        terminated = tensordict.get(("next", self.tensor_keys.terminated), None)
        not_term = 1.0 if terminated is None else (~terminated).reshape(next_value.shape).to(reward.dtype)
        target = reward + self.gamma * not_term * next_value
        return target.clamp(*self.target_bounds), info

    # ------------------------------------------------------------------ losses
    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        pred = self.call_net("value", tensordict).squeeze(-1)
        target, info = self.value_target(tensordict)
        loss = distance_loss(pred, target, loss_function=self.loss_function).mean()
        with torch.no_grad():
            metadata = {
                "pred_value": pred.mean(),
                "pred_value_max": pred.max(),
                "pred_value_min": pred.min(),
                "target_value": target.mean(),
                "target_value_max": target.max(),
                "target_value_min": target.min(),
                "td_error": (pred - target).abs().mean(),
                **info,
            }
        return loss, metadata

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        action_key = self.actor_network.out_keys[0]
        action = self.call_net("actor", tensordict)
        q = self.call_net("detached_value", tensordict, **{action_key: action}).squeeze(-1)
        penalty = (action / self.max_action).square().mean()
        loss = -q.mean() + self.action_l2 * penalty
        return loss, {"actor_q": q.mean().detach(), "action_l2": penalty.detach()}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_value, metadata = self.loss_value(tensordict)
        loss_actor, metadata_actor = self.loss_actor(tensordict)
        metadata.update(metadata_actor)
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **metadata}, batch_size=[])
