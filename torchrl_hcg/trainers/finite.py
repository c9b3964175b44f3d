"""Cheap finiteness checks of a training run: a NaN or inf stops the run, naming what and when."""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase


class NonFiniteError(FloatingPointError):
    """A loss, target, reward, observation or parameter became NaN or infinite.

    The message names the quantity and the epoch; the run stops before evaluating or
    checkpointing that epoch, so the last checkpoint written is the last good one.
    """


def _where(trainer: Any) -> str:
    c = trainer.counters
    per_epoch = getattr(getattr(trainer, "config", None), "cycles_per_epoch", c.cycle + 1)
    return f"in epoch {c.epoch + 1} (cycle {min(c.cycle + 1, per_epoch)}, {c.env_steps} env steps)"


def _stop(trainer: Any, what: str) -> NonFiniteError:
    return NonFiniteError(
        f"Non-finite {what} {_where(trainer)}: the run stops; no evaluation or checkpoint of this epoch "
        "is written, the last checkpoint is the last good one."
    )


def _bad_leaves(td: TensorDictBase, keys: Iterable) -> list[str]:
    bad = []
    for key in keys:
        value = td.get(key, None)
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append("/".join(key) if isinstance(key, tuple) else str(key))
    return bad


#: the update metrics checked every cycle
LOSS_PREFIXES = ("loss", "target")

#: the collected quantities checked every cycle
EPISODE_KEYS = (
    ("next", "reward"),
    "observation",
    ("next", "observation"),
    "achieved_goal",
    ("next", "achieved_goal"),
    "desired_goal",
    "action",
)


def check_episodes(trainer: Any, episodes: TensorDictBase | None) -> None:
    """Raises :class:`NonFiniteError` if the rewards, observations, goals or actions of the
    episodes just collected hold NaN or inf."""
    if episodes is None:
        return
    bad = _bad_leaves(episodes, EPISODE_KEYS)
    if bad:
        raise _stop(trainer, "collected " + ", ".join(bad))


def check_losses(trainer: Any, losses: Mapping[str, float] | None) -> None:
    """Raises :class:`NonFiniteError` if a loss or target statistic of the last update
    (``loss_*``, ``target_*``: the update's means over its gradient steps) is NaN or inf.
    Diagnostics that are NaN by definition when empty (``hcg/mean_F``) are not checked."""
    bad = [
        f"train/{k}={v}"
        for k, v in (losses or {}).items()
        if k.startswith(LOSS_PREFIXES) and not math.isfinite(float(v))
    ]
    if bad:
        raise _stop(trainer, "loss/target " + ", ".join(bad))


def non_finite_parameters(trainer: Any) -> list[str]:
    """Names of the loss's parameters and buffers (actor, critic, their targets, the
    normaliser's statistics) that hold NaN or inf."""
    bad = []
    for name, t in list(trainer.loss.named_parameters()) + list(trainer.loss.named_buffers()):
        if t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all()):
            bad.append(name)
    return bad


def check_parameters(trainer: Any) -> None:
    """Raises :class:`NonFiniteError` naming the parameters that hold NaN or inf."""
    bad = non_finite_parameters(trainer)
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise _stop(trainer, "parameters " + shown)


def check_cycle(trainer: Any, losses: Mapping[str, float] | None, episodes: TensorDictBase | None) -> None:
    """The per-cycle guard of :meth:`GoalDDPGTrainer.train`: episodes, losses, parameters.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> from torchrl_hcg.trainers.ddpg import Counters
        >>> t = SimpleNamespace(counters=Counters(epoch=2), loss=torch.nn.Linear(2, 2))
        >>> check_cycle(t, {"loss_value": 0.5}, None)
        >>> try:
        ...     check_cycle(t, {"loss_value": float("nan")}, None)
        ... except NonFiniteError as err:
        ...     print(str(err).split(":")[0])
        Non-finite loss/target train/loss_value=nan in epoch 3 (cycle 1, 0 env steps)
    """
    check_episodes(trainer, episodes)
    check_losses(trainer, losses)
    check_parameters(trainer)
