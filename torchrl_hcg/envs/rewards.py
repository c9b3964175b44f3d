"""Vectorised sparse goal rewards on batched torch tensors.

Every reward function here is a pure tensor function of ``(achieved_goal, desired_goal)``
that reproduces the sparse ``compute_reward`` of the corresponding environment without
calling it, so that hindsight relabelling (HER, HCG) can recompute rewards for whole
batches at once, on any device.

All reward functions share one contract:

* ``reward_fn(achieved_goal, desired_goal)`` takes two tensors of shape ``[..., G]`` and
  returns a float32 tensor of shape ``[..., 1]`` holding ``-1.0`` (goal not reached) or
  ``0.0`` (goal reached);
* ``reward_fn.success(achieved_goal, desired_goal)`` returns the matching boolean tensor of
  shape ``[..., 1]``, so that ``reward == success.float() - 1`` always holds;
* a ``ValueError`` naming both shapes is raised when the last dimensions differ (or differ
  from the goal size the reward expects). Leading (batch) dimensions are broadcast.

Distances are computed in float64 whatever the input dtype, so that the decision at the
threshold is the one the (numpy, float64) environment takes on the same numbers.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import torch
from torch import Tensor

__all__ = [
    "GoalReward",
    "FetchReward",
    "HandReachReward",
    "HandReward",
    "PointMassReward",
    "make_reward_fn",
]

logger = logging.getLogger(__name__)

# same constant as gymnasium_robotics.utils.rotations._EPS4
_EPS4 = torch.finfo(torch.float64).eps * 4.0


def _check_goals(
    achieved_goal: Tensor, desired_goal: Tensor, goal_dim: int | None, name: str
) -> None:
    if not isinstance(achieved_goal, Tensor) or not isinstance(desired_goal, Tensor):
        raise TypeError(
            f"{name} expects torch.Tensor goals, got achieved_goal of type "
            f"{type(achieved_goal).__name__} and desired_goal of type "
            f"{type(desired_goal).__name__}."
        )
    if achieved_goal.ndim == 0 or desired_goal.ndim == 0:
        raise ValueError(
            f"{name}: goals must have a goal dimension, got achieved_goal shape "
            f"{tuple(achieved_goal.shape)} and desired_goal shape {tuple(desired_goal.shape)}."
        )
    if achieved_goal.shape[-1] != desired_goal.shape[-1]:
        raise ValueError(
            f"{name}: last dimensions of the goals differ: achieved_goal shape "
            f"{tuple(achieved_goal.shape)} vs desired_goal shape {tuple(desired_goal.shape)}."
        )
    if goal_dim is not None and achieved_goal.shape[-1] != goal_dim:
        raise ValueError(
            f"{name}: expected goals with last dimension {goal_dim}, got achieved_goal shape "
            f"{tuple(achieved_goal.shape)} and desired_goal shape {tuple(desired_goal.shape)}."
        )


class GoalReward:
    """Base class of the sparse goal rewards.

    Subclasses implement :meth:`success`; calling the object returns
    ``success.float() - 1``: ``0.0`` where the goal is reached, ``-1.0`` elsewhere.

    Args:
        goal_dim (int, optional): the goal size the reward expects; ``None`` accepts any.

    Examples:
        >>> import torch
        >>> class BoxReward(GoalReward):  # reached when every coordinate is within 0.1
        ...     goal_dim = 2
        ...     def success(self, achieved_goal, desired_goal):
        ...         self._check(achieved_goal, desired_goal)
        ...         return ((achieved_goal - desired_goal).abs() < 0.1).all(-1, keepdim=True)
        >>> reward_fn = BoxReward()
        >>> ag = torch.zeros(3, 2)
        >>> dg = torch.tensor([[0.05, -0.05], [0.2, 0.0], [0.0, 0.09]])
        >>> reward_fn(ag, dg).squeeze(-1)
        tensor([ 0., -1.,  0.])
        >>> reward_fn.success(ag, dg).squeeze(-1)
        tensor([ True, False,  True])
        >>> reward_fn(torch.zeros(3), torch.zeros(2))
        Traceback (most recent call last):
        ...
        ValueError: BoxReward: last dimensions of the goals differ: achieved_goal shape (3,) vs desired_goal shape (2,).
    """

    goal_dim: int | None = None

    def success(self, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        """Boolean tensor of shape ``[..., 1]``: ``True`` where the goal is reached."""
        raise NotImplementedError

    def __call__(self, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        return self.success(achieved_goal, desired_goal).to(torch.float32) - 1.0

    def _check(self, achieved_goal: Tensor, desired_goal: Tensor) -> None:
        _check_goals(achieved_goal, desired_goal, self.goal_dim, type(self).__name__)


class FetchReward(GoalReward):
    """Sparse reward of the Fetch tasks: ``r = -(||ag - dg||_2 > distance_threshold)``.

    Equal to ``env.unwrapped.compute_reward(ag, dg, info)`` of the sparse
    ``FetchReach/Push/Slide/PickAndPlace`` environments (threshold 0.05). Note that the
    environment's own ``info["is_success"]`` uses a strict ``d < threshold`` while its
    reward uses ``d <= threshold``; :meth:`success` follows the reward (they differ only on
    the measure-zero set ``d == threshold``).

    Args:
        distance_threshold (float): success radius in goal units. Defaults to ``0.05``.
        goal_dim (int, optional): expected goal size; ``None`` (default) accepts any.

    Examples:
        >>> import torch
        >>> reward_fn = FetchReward(distance_threshold=0.05)
        >>> ag = torch.zeros(4, 3)
        >>> dg = torch.tensor(
        ...     [[0.0, 0.0, 0.01], [0.1, 0.0, 0.0], [0.0, 0.04, 0.0], [1.0, 1.0, 1.0]]
        ... )
        >>> reward_fn(ag, dg).squeeze(-1)
        tensor([ 0., -1.,  0., -1.])
        >>> reward_fn.success(ag, dg).shape
        torch.Size([4, 1])
    """

    def __init__(self, distance_threshold: float = 0.05, goal_dim: int | None = None) -> None:
        if not distance_threshold > 0:
            raise ValueError(f"distance_threshold must be > 0, got {distance_threshold}.")
        self.distance_threshold = float(distance_threshold)
        self.goal_dim = goal_dim

    def distance(self, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        """Euclidean goal distance (float64) of shape ``[..., 1]``."""
        self._check(achieved_goal, desired_goal)
        diff = achieved_goal.to(torch.float64) - desired_goal.to(torch.float64)
        return torch.linalg.vector_norm(diff, dim=-1, keepdim=True)

    def success(self, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        """``True`` where ``||ag - dg|| <= distance_threshold``; shape ``[..., 1]``."""
        return ~(self.distance(achieved_goal, desired_goal) > self.distance_threshold)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(distance_threshold={self.distance_threshold}, "
            f"goal_dim={self.goal_dim})"
        )


class HandReachReward(FetchReward):
    """Sparse reward of ``HandReach``: the 15-d fingertip goal within ``distance_threshold``.

    Args:
        distance_threshold (float): success radius. Defaults to ``0.01`` (the env's value).

    Examples:
        >>> import torch
        >>> reward_fn = HandReachReward()
        >>> ag = torch.zeros(2, 15)
        >>> dg = torch.zeros(2, 15); dg[1, 0] = 0.02
        >>> reward_fn(ag, dg).squeeze(-1)
        tensor([ 0., -1.])
    """

    def __init__(self, distance_threshold: float = 0.01) -> None:
        super().__init__(distance_threshold=distance_threshold, goal_dim=15)


class PointMassReward(FetchReward):
    """Sparse reward of :class:`~torchrl_hcg.envs.PointMassGoalEnv`.

    ``r = -(||ag - dg||_2 > tolerance)`` on 2-d positions.

    Args:
        tolerance (float): success radius. Defaults to ``0.05``.

    Examples:
        >>> import torch
        >>> reward_fn = PointMassReward(tolerance=0.05)
        >>> reward_fn(torch.tensor([0.0, 0.0]), torch.tensor([0.03, 0.0]))
        tensor([0.])
    """

    def __init__(self, tolerance: float = 0.05) -> None:
        super().__init__(distance_threshold=tolerance, goal_dim=2)

    @property
    def tolerance(self) -> float:
        """The success radius."""
        return self.distance_threshold

    def __repr__(self) -> str:
        return f"{type(self).__name__}(tolerance={self.tolerance})"


# --------------------------------------------------------------------------------------
# quaternion helpers: torch ports of the formulas of gymnasium_robotics.utils.rotations
# (w, x, y, z convention), batched over the leading dimensions.


def _quat_mul(q0: Tensor, q1: Tensor) -> Tensor:
    w0, x0, y0, z0 = q0.unbind(-1)
    w1, x1, y1, z1 = q1.unbind(-1)
    w = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
    x = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1
    y = w0 * y1 + y0 * w1 + z0 * x1 - x0 * z1
    z = w0 * z1 + z0 * w1 + x0 * y1 - y0 * x1
    return torch.stack([w, x, y, z], dim=-1)


def _quat_conjugate(q: Tensor) -> Tensor:
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def _quat2mat(quat: Tensor) -> Tensor:
    w, x, y, z = quat.unbind(-1)
    nq = (quat * quat).sum(-1)
    s = 2.0 / nq
    X, Y, Z = x * s, y * s, z * s
    wX, wY, wZ = w * X, w * Y, w * Z
    xX, xY, xZ = x * X, x * Y, x * Z
    yY, yZ, zZ = y * Y, y * Z, z * Z
    rows = [
        torch.stack([1.0 - (yY + zZ), xY - wZ, xZ + wY], -1),
        torch.stack([xY + wZ, 1.0 - (xX + zZ), yZ - wX], -1),
        torch.stack([xZ - wY, yZ + wX, 1.0 - (xX + yY)], -1),
    ]
    mat = torch.stack(rows, -2)
    # rotations.quat2mat returns the identity where the norm is ~0
    return torch.where(
        (nq > torch.finfo(torch.float64).eps)[..., None, None],
        mat,
        torch.eye(3, dtype=quat.dtype, device=quat.device).expand_as(mat),
    )


def _mat2euler(mat: Tensor) -> Tensor:
    cy = torch.sqrt(mat[..., 2, 2] * mat[..., 2, 2] + mat[..., 1, 2] * mat[..., 1, 2])
    cond = cy > _EPS4
    e2 = torch.where(
        cond,
        -torch.atan2(mat[..., 0, 1], mat[..., 0, 0]),
        -torch.atan2(-mat[..., 1, 0], mat[..., 1, 1]),
    )
    e1 = -torch.atan2(-mat[..., 0, 2], cy)
    e0 = torch.where(
        cond, -torch.atan2(mat[..., 1, 2], mat[..., 2, 2]), torch.zeros_like(cy)
    )
    return torch.stack([e0, e1, e2], dim=-1)


def _euler2quat(euler: Tensor) -> Tensor:
    ai, aj, ak = euler[..., 2] / 2, -euler[..., 1] / 2, euler[..., 0] / 2
    si, sj, sk = torch.sin(ai), torch.sin(aj), torch.sin(ak)
    ci, cj, ck = torch.cos(ai), torch.cos(aj), torch.cos(ak)
    cc, cs = ci * ck, ci * sk
    sc, ss = si * ck, si * sk
    w = cj * cc + sj * ss
    x = cj * cs - sj * sc
    y = -(cj * ss + sj * cc)
    z = cj * sc - sj * cs
    return torch.stack([w, x, y, z], dim=-1)


_TARGET_POSITIONS = ("ignore", "fixed", "random")
_TARGET_ROTATIONS = ("ignore", "fixed", "xyz", "z", "parallel")


class HandReward(GoalReward):
    """Sparse reward of the Shadow-hand manipulation tasks (``HandManipulate*``).

    The goal is a 7-d object pose ``(x, y, z, qw, qx, qy, qz)``. Replicates
    ``BaseManipulateEnv.compute_reward`` of gymnasium-robotics 1.4.2 for
    ``reward_type="sparse"``:

    * position distance ``d_pos = ||ag[:3] - dg[:3]||`` (``0`` when
      ``target_position == "ignore"``);
    * rotation distance ``d_rot = 2 * arccos(clip(w(q_a * conj(q_b)), -1, 1))`` on the last 4
      components (``0`` when ``target_rotation == "ignore"``); with
      ``ignore_z_target_rotation`` (the Pen tasks) the achieved quaternion first gets the
      desired goal's Euler z angle, through the same Euler conversion as the env;
    * success ``= (d_pos < distance_threshold) & (d_rot < rotation_threshold)``, reward
      ``= success - 1``.

    Note: the Pen envs' own ``compute_reward`` mishandles *batched* inputs
    (``euler_a[2] = euler_b[2]`` overwrites the third batch row instead of the z angle);
    this class implements the per-sample semantics, i.e. it equals the env's
    ``compute_reward`` called on one goal pair at a time.

    Args:
        distance_threshold (float): position threshold in metres. Defaults to ``0.01``.
        rotation_threshold (float): rotation threshold in radians. Defaults to ``0.1``.
        target_position (str): ``"fixed"``, ``"random"`` or ``"ignore"``. Defaults to
            ``"random"``.
        target_rotation (str): ``"ignore"``, ``"fixed"``, ``"xyz"``, ``"z"`` or
            ``"parallel"``. Defaults to ``"xyz"``.
        ignore_z_target_rotation (bool): ignore the z Euler angle of the rotation (Pen).
            Defaults to ``False``.

    Examples:
        >>> import torch
        >>> reward_fn = HandReward(target_position="ignore", target_rotation="xyz")
        >>> ag = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]]).repeat(2, 1)
        >>> dg = ag.clone()
        >>> dg[1, 3:] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # a half turn about x
        >>> reward_fn(ag, dg).squeeze(-1)
        tensor([ 0., -1.])
    """

    goal_dim = 7

    def __init__(
        self,
        distance_threshold: float = 0.01,
        rotation_threshold: float = 0.1,
        target_position: Literal["fixed", "random", "ignore"] = "random",
        target_rotation: Literal["ignore", "fixed", "xyz", "z", "parallel"] = "xyz",
        ignore_z_target_rotation: bool = False,
    ) -> None:
        if target_position not in _TARGET_POSITIONS:
            raise ValueError(
                f"target_position must be one of {_TARGET_POSITIONS}, got {target_position!r}."
            )
        if target_rotation not in _TARGET_ROTATIONS:
            raise ValueError(
                f"target_rotation must be one of {_TARGET_ROTATIONS}, got {target_rotation!r}."
            )
        self.distance_threshold = float(distance_threshold)
        self.rotation_threshold = float(rotation_threshold)
        self.target_position = target_position
        self.target_rotation = target_rotation
        self.ignore_z_target_rotation = bool(ignore_z_target_rotation)

    def distances(self, achieved_goal: Tensor, desired_goal: Tensor) -> tuple[Tensor, Tensor]:
        """Position and rotation distances ``(d_pos, d_rot)``, float64, shape ``[..., 1]``."""
        self._check(achieved_goal, desired_goal)
        a = achieved_goal.to(torch.float64)
        b = desired_goal.to(torch.float64)
        a, b = torch.broadcast_tensors(a, b)
        zeros = torch.zeros_like(a[..., :1])
        if self.target_position != "ignore":
            d_pos = torch.linalg.vector_norm(a[..., :3] - b[..., :3], dim=-1, keepdim=True)
        else:
            d_pos = zeros
        if self.target_rotation != "ignore":
            quat_a, quat_b = a[..., 3:], b[..., 3:]
            if self.ignore_z_target_rotation:
                euler_a = _mat2euler(_quat2mat(quat_a))
                euler_b = _mat2euler(_quat2mat(quat_b))
                euler_a = torch.cat([euler_a[..., :2], euler_b[..., 2:]], dim=-1)
                quat_a = _euler2quat(euler_a)
            quat_diff = _quat_mul(quat_a, _quat_conjugate(quat_b))
            d_rot = 2 * torch.arccos(quat_diff[..., :1].clamp(-1.0, 1.0))
        else:
            d_rot = zeros
        return d_pos, d_rot

    def success(self, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        """``(d_pos < distance_threshold) & (d_rot < rotation_threshold)``, shape ``[..., 1]``."""
        d_pos, d_rot = self.distances(achieved_goal, desired_goal)
        return (d_pos < self.distance_threshold) & (d_rot < self.rotation_threshold)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(distance_threshold={self.distance_threshold}, "
            f"rotation_threshold={self.rotation_threshold}, "
            f"target_position={self.target_position!r}, "
            f"target_rotation={self.target_rotation!r}, "
            f"ignore_z_target_rotation={self.ignore_z_target_rotation})"
        )


# --------------------------------------------------------------------------------------
# reward from an env id

# Thresholds that gymnasium-robotics 1.4.2 hard-codes in the env classes (they cannot be
# changed through gym.make kwargs): every Fetch env uses 0.05; the Pen envs use a 0.05
# position threshold and ignore the z rotation; the other manipulate envs default to 0.01.
_FETCH_THRESHOLD = 0.05
_HAND_REACH_THRESHOLD = 0.01
_HAND_DEFAULTS: dict[str, Any] = {
    "distance_threshold": 0.01,
    "rotation_threshold": 0.1,
    "ignore_z_target_rotation": False,
}
_PEN_OVERRIDES: dict[str, Any] = {"distance_threshold": 0.05, "ignore_z_target_rotation": True}


def make_reward_fn(env_id: str, **env_kwargs: Any) -> GoalReward:
    """Return the vectorised sparse reward function of a goal task.

    Settings (thresholds, ignored goal parts) are read from the registered gymnasium spec
    kwargs, merged with ``env_kwargs`` (the kwargs you would pass to ``gym.make``), falling
    back to the env classes' defaults, so that the result equals the env's own
    ``compute_reward``.

    Args:
        env_id (str): a goal task id (see :data:`~torchrl_hcg.envs.GOAL_TASKS`), or
            ``"PointMassGoal-v0"``.
        **env_kwargs: env construction kwargs overriding the registered ones (e.g.
            ``tolerance`` for the point mass env).

    Raises:
        ValueError: for an unknown id, a non-goal env or a dense-reward variant.

    Examples:
        >>> import torch
        >>> reward_fn = make_reward_fn("FetchPush-v4")
        >>> reward_fn
        FetchReward(distance_threshold=0.05, goal_dim=3)
        >>> reward_fn(torch.zeros(8, 3), torch.zeros(8, 3)).shape
        torch.Size([8, 1])
    """
    from torchrl_hcg.envs.goal_env import _registered_kwargs, task_family

    family = task_family(env_id)
    if family == "point_mass":
        from torchrl_hcg.envs.point_mass import PointMassGoalEnv

        tol = env_kwargs.get("tolerance", PointMassGoalEnv.DEFAULT_TOLERANCE)
        return PointMassReward(tolerance=tol)

    entry_point, kwargs = _registered_kwargs(env_id)
    kwargs.update(env_kwargs)
    reward_type = kwargs.get("reward_type", "sparse")
    if reward_type != "sparse":
        raise ValueError(
            f"make_reward_fn({env_id!r}): only sparse rewards are supported, the env has "
            f"reward_type={reward_type!r}."
        )
    if family == "fetch":
        return FetchReward(distance_threshold=_FETCH_THRESHOLD, goal_dim=3)
    if family == "hand_reach":
        return HandReachReward(
            distance_threshold=kwargs.get("distance_threshold", _HAND_REACH_THRESHOLD)
        )
    if family == "hand":
        settings = dict(_HAND_DEFAULTS)
        for key in ("distance_threshold", "rotation_threshold", "ignore_z_target_rotation"):
            if key in kwargs:
                settings[key] = kwargs[key]
        if "Pen" in entry_point:
            settings.update(_PEN_OVERRIDES)
        if "target_position" not in kwargs or "target_rotation" not in kwargs:
            raise ValueError(
                f"make_reward_fn({env_id!r}): the registered kwargs lack 'target_position' "
                f"or 'target_rotation' (found {sorted(kwargs)})."
            )
        return HandReward(
            target_position=kwargs["target_position"],
            target_rotation=kwargs["target_rotation"],
            **settings,
        )
    raise ValueError(f"make_reward_fn: no reward for family {family!r} of {env_id!r}.")
