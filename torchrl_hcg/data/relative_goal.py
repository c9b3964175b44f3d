"""The relative goal g̃ = g - g_s of Section 3.1, as a TorchRL transform."""
from __future__ import annotations

from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.envs.transforms import Transform

from torchrl_hcg.functional import relative_goal


def _next(key: NestedKey) -> tuple:
    return unravel_key(("next", key))


class RelativeGoal(Transform):
    """Writes ``relative_goal = desired_goal - achieved_goal`` at the root and in ``next``.

    Place it after :class:`~torchrl_hcg.data.HERRelabel` in a replay buffer's transform so
    it is computed from the relabelled goal (never stale); it also works as an env
    transform. Its output is what :class:`~torchrl_hcg.data.ReplayNeighbourIndex` queries
    read (``relative_goal_key``): the HCG loss's neighbour search for ``(s_{t+1}, g̃)`` uses
    ``("next", "relative_goal")`` of the batch instead of recomputing it. For rotation goals
    (Hand tasks) the difference is taken component-wise on the stored representation
    (position and quaternion), see ``docs/method.md``.

    Keyword Args:
        desired_goal_key, achieved_goal_key, out_key: the keys read and written; the same
            names are used under ``"next"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"desired_goal": torch.ones(2, 3), "achieved_goal": torch.zeros(2, 3),
        ...     "next": {"desired_goal": torch.ones(2, 3), "achieved_goal": torch.full((2, 3), 0.25)}}, [2])
        >>> out = RelativeGoal()(td)
        >>> out["relative_goal"][0].tolist(), out["next", "relative_goal"][0].tolist()
        ([1.0, 1.0, 1.0], [0.75, 0.75, 0.75])
    """

    def __init__(
        self,
        *,
        desired_goal_key: NestedKey = "desired_goal",
        achieved_goal_key: NestedKey = "achieved_goal",
        out_key: NestedKey = "relative_goal",
    ) -> None:
        super().__init__(in_keys=[desired_goal_key, achieved_goal_key], out_keys=[out_key])
        self.desired_goal_key = desired_goal_key
        self.achieved_goal_key = achieved_goal_key
        self.out_key = out_key

    def _write(self, td: TensorDictBase, prefix: bool) -> None:
        dk, ak, ok = self.desired_goal_key, self.achieved_goal_key, self.out_key
        if prefix:
            dk, ak, ok = _next(dk), _next(ak), _next(ok)
        desired = td.get(dk, None)
        achieved = td.get(ak, None)
        if desired is None or achieved is None:
            if prefix:
                return
            missing = [str(k) for k, v in ((dk, desired), (ak, achieved)) if v is None]
            raise KeyError(f"RelativeGoal needs {missing} in the tensordict; found {list(td.keys(True, True))}.")
        if desired.shape != achieved.shape:
            raise ValueError(
                f"{dk!r} of shape {tuple(desired.shape)} and {ak!r} of shape {tuple(achieved.shape)} differ."
            )
        td.set(ok, relative_goal(desired, achieved))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._write(tensordict, prefix=False)
        self._write(tensordict, prefix=True)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._write(next_tensordict, prefix=False)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._write(tensordict_reset, prefix=False)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        from torchrl.data import Unbounded

        ref = observation_spec[self.desired_goal_key]
        observation_spec[self.out_key] = Unbounded(shape=ref.shape, dtype=ref.dtype, device=ref.device)
        return observation_spec
