"""Replayable resets: an env remembers the random state each reset started from.

A run is checkpointed between cycles, when every training episode has ended and the
collector has already reset its envs for the next one. To resume *exactly* (the resumed
run equals the uninterrupted one, float for float), the checkpoint stores the random state
each env's last reset started from (:meth:`ReplayableReset.last_reset_state`); on resume
the env is put back to it (:meth:`ReplayableReset.rewind_reset`) and reset again, which
makes the same initial state, and the process's torch generator (which draws the
exploration noise of a policy run beside the env, in a collector worker) is put back to
where it was, since nothing draws from it between that reset and the checkpoint.
"""
from __future__ import annotations

from typing import Any

import torch

__all__ = ["ReplayableReset"]


class ReplayableReset:
    """Mixin for an :class:`~torchrl.envs.EnvBase` whose resets draw from its own generators:
    its subclasses implement ``_rng_state()`` / ``_set_rng_state(state)`` and call
    :meth:`_snapshot_reset` first thing in ``_reset``.

    Examples:
        >>> import torch
        >>> from torchrl_hcg.envs import make_goal_env
        >>> env = make_goal_env("PointMassGoal-v0", seed=0)
        >>> first = env.reset()["desired_goal"]
        >>> state = env.last_reset_state()
        >>> _ = env.reset()  # the run goes on ...
        >>> env.rewind_reset(state)  # ... and is resumed from a checkpoint taken after `first`
        >>> bool((env.reset()["desired_goal"] == first).all())
        True
    """

    _reset_snapshot: dict[str, Any] | None = None

    def _rng_state(self) -> Any:  # pragma: no cover - implemented by the envs
        raise NotImplementedError

    def _set_rng_state(self, state: Any) -> None:  # pragma: no cover - implemented by the envs
        raise NotImplementedError

    def _snapshot_reset(self) -> None:
        self._reset_snapshot = {"env": self._rng_state(), "torch": torch.get_rng_state()}

    def last_reset_state(self) -> dict[str, Any] | None:
        """The random state the last reset started from: ``{"env": <the env's generators>,
        "torch": <this process's torch generator>}``, or ``None`` before the first reset."""
        return self._reset_snapshot

    def rewind_reset(self, state: dict[str, Any], *, process_rng: bool = False) -> None:
        """Puts the env's generators back to ``state`` (from :meth:`last_reset_state`), so the
        next reset makes the same initial state as that one did; with ``process_rng`` this
        process's torch generator too (set it in a collector worker, where it draws the
        exploration noise; not in the learner's process, whose generator the trainer restores)."""
        if not isinstance(state, dict) or "env" not in state or "torch" not in state:
            raise ValueError(f"rewind_reset expects a state from last_reset_state(), got {type(state).__name__}.")
        self._set_rng_state(state["env"])
        if process_rng:
            torch.set_rng_state(state["torch"])
