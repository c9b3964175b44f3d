"""A 2-D point-mass goal-reaching environment written as a native, batched TorchRL env.

It has the key layout of the robotics goal envs made by :func:`~torchrl_hcg.envs.make_goal_env`
(``observation``, ``achieved_goal``, ``desired_goal``, ``is_success``, ``step_count``, sparse
reward -1/0, truncation only) so that algorithms can be tested end to end in seconds.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_hcg.envs.reset_state import ReplayableReset
from torchrl_hcg.envs.rewards import PointMassReward

__all__ = ["PointMassGoalEnv"]

logger = logging.getLogger(__name__)


def done_spec(batch_size: Sequence[int], device: torch.device | str | None) -> Composite:
    """The ``done``/``terminated``/``truncated`` flags ``[*batch_size, 1]`` of the goal envs.

    Example:
        >>> sorted(done_spec([2], "cpu").keys())
        ['done', 'terminated', 'truncated']
    """
    bs = tuple(batch_size)
    flags = ("done", "terminated", "truncated")
    return Composite(
        {k: Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=device) for k in flags}, shape=bs, device=device
    )


class PointMassGoalEnv(ReplayableReset, EnvBase):
    """Batched 2-D point mass that must reach a goal in the box ``[-1, 1]^2``.

    Dynamics (kinematic): ``pos <- clip(pos + action_scale * clip(action, -1, 1), -1, 1)``.
    The observation is ``[position, velocity]`` (4-d, velocity = displacement of the last
    step), the achieved goal is the position, the desired goal is drawn uniformly in the box
    at reset, as is the initial position. The reward is sparse:
    ``-(||pos - goal|| > tolerance)`` (-1 / 0), ``is_success = reward == 0``. Episodes end only
    by truncation after ``horizon`` steps (``truncated = done = True``, ``terminated`` always
    ``False``).

    The env is stateless: the state lives in the tensordict (``achieved_goal``,
    ``desired_goal``, ``step_count``), so it can be reset partially through ``"_reset"`` and
    rolled out from any given goal. Randomness comes from the env's own
    :class:`torch.Generator`, seeded by :meth:`set_seed`.

    Args:
        batch_size (sequence of int, optional): batch shape, e.g. ``[]`` or ``[n]``.
            Defaults to ``[]``.
        horizon (int, optional): episode length. Defaults to ``25``.
        tolerance (float, optional): success radius. Defaults to ``0.05``.
        action_scale (float, optional): largest displacement per step and axis. Defaults
            to ``0.15``.
        device (torch.device, optional): device of the tensors. Defaults to ``"cpu"``.
        seed (int, optional): seed of the env's generator; random when ``None``.

    Examples:
        >>> env = PointMassGoalEnv(batch_size=[8], seed=0)
        >>> td = env.rollout(env.horizon)
        >>> td.shape
        torch.Size([8, 25])
        >>> bool(td["next", "truncated"][:, -1].all())
        True
        >>> sorted(td["next"].keys())[:3]
        ['achieved_goal', 'desired_goal', 'done']
    """

    DEFAULT_HORIZON: int = 25
    DEFAULT_TOLERANCE: float = 0.05
    DEFAULT_ACTION_SCALE: float = 0.15
    BOX: float = 1.0

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size | int | None = None,
        *,
        horizon: int = DEFAULT_HORIZON,
        tolerance: float = DEFAULT_TOLERANCE,
        action_scale: float = DEFAULT_ACTION_SCALE,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        if batch_size is None:
            batch_size = torch.Size([])
        elif isinstance(batch_size, int):
            batch_size = torch.Size([batch_size])
        else:
            batch_size = torch.Size(batch_size)
        if int(horizon) < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon}.")
        if not tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {tolerance}.")
        if not action_scale > 0:
            raise ValueError(f"action_scale must be > 0, got {action_scale}.")
        super().__init__(device=device, batch_size=batch_size)
        self.horizon = int(horizon)
        self.tolerance = float(tolerance)
        self.action_scale = float(action_scale)
        self.reward_fn = PointMassReward(tolerance=self.tolerance)
        self._make_specs()
        self.rng = torch.Generator(device=self.device)
        self._set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        bs = self.batch_size
        dev = self.device
        box = self.BOX
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 4), dtype=torch.float32, device=dev),
            achieved_goal=Bounded(-box, box, shape=(*bs, 2), dtype=torch.float32, device=dev),
            desired_goal=Bounded(-box, box, shape=(*bs, 2), dtype=torch.float32, device=dev),
            is_success=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            step_count=Bounded(
                0, self.horizon, shape=(*bs, 1), dtype=torch.int64, device=dev
            ),
            shape=bs,
            device=dev,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 2), dtype=torch.float32, device=dev)
        self.reward_spec = Bounded(-1.0, 0.0, shape=(*bs, 1), dtype=torch.float32, device=dev)
        self.done_spec = done_spec(bs, dev)

    @property
    def max_episode_steps(self) -> int:
        """Alias of :attr:`horizon`."""
        return self.horizon

    # ------------------------------------------------------------------ API
    def compute_reward(self, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        """Sparse reward ``-(||ag - dg|| > tolerance)``, float32 of shape ``[..., 1]``."""
        return self.reward_fn(achieved_goal, desired_goal)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.rng.manual_seed(int(seed))

    def _uniform(self) -> Tensor:
        u = torch.rand(
            (*self.batch_size, 2), generator=self.rng, device=self.device, dtype=torch.float32
        )
        return (2 * u - 1) * self.BOX

    def _rng_state(self) -> torch.Tensor:
        return self.rng.get_state()

    def _set_rng_state(self, state: torch.Tensor) -> None:
        self.rng.set_state(state)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._snapshot_reset()  # a checkpoint after this reset can make it again (ReplayableReset)
        bs = self.batch_size
        pos = self._uniform()
        goal = self._uniform()
        vel = torch.zeros_like(pos)
        step = torch.zeros((*bs, 1), dtype=torch.int64, device=self.device)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is not None and not bool(reset.all()):
            missing = [
                k
                for k in ("observation", "achieved_goal", "desired_goal", "step_count")
                if k not in tensordict.keys()  # noqa: SIM118 (TensorDict: membership by keys())
            ]
            if missing:
                raise KeyError(
                    f"PointMassGoalEnv: a partial reset ('_reset' not all True) needs the "
                    f"current state in the tensordict, missing keys {missing}."
                )
            mask = reset.reshape(*bs, 1).to(self.device)
            pos = torch.where(mask, pos, tensordict.get("achieved_goal"))
            goal = torch.where(mask, goal, tensordict.get("desired_goal"))
            vel = torch.where(mask, vel, tensordict.get("observation")[..., 2:])
            step = torch.where(mask, step, tensordict.get("step_count"))
        success = self.reward_fn.success(pos, goal)
        false = torch.zeros((*bs, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": torch.cat([pos, vel], -1),
                "achieved_goal": pos,
                "desired_goal": goal,
                "is_success": success,
                "step_count": step,
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=bs,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        pos = tensordict.get("achieved_goal")
        goal = tensordict.get("desired_goal")
        step = tensordict.get("step_count")
        action = tensordict.get("action").clamp(-1.0, 1.0)
        new_pos = (pos + self.action_scale * action).clamp(-self.BOX, self.BOX)
        vel = new_pos - pos
        success = self.reward_fn.success(new_pos, goal)
        reward = success.to(torch.float32) - 1.0
        step = step + 1
        truncated = step >= self.horizon
        return TensorDict(
            {
                "observation": torch.cat([new_pos, vel], -1),
                "achieved_goal": new_pos,
                "desired_goal": goal.clone(),
                "is_success": success,
                "step_count": step,
                "reward": reward,
                "done": truncated.clone(),
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated,
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )
