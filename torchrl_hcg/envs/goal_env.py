"""Goal-conditioned environments with one TorchRL key layout.

:func:`make_goal_env` builds the gymnasium-robotics Fetch and Shadow-hand tasks (through
:class:`torchrl.envs.GymEnv`) and the small :class:`~torchrl_hcg.envs.PointMassGoalEnv` with the
same spec. ``env.rollout(T)`` returns::

    observation, achieved_goal, desired_goal        float32
    action                                          float32
    step_count                                      int64  [1]
    is_success, done, terminated, truncated         bool   [1]
    next: observation, achieved_goal, desired_goal, reward (float32 [1], -1 / 0),
          done, terminated, truncated, is_success, step_count

Episodes end only by truncation at the horizon ``T`` (``terminated`` is always ``False``).

Ids registered in gymnasium but absent from :data:`GOAL_TASKS` are accepted when they are goal
envs (dict observation with ``observation``, ``achieved_goal``, ``desired_goal``), have a
sparse reward and their family can be inferred from the id prefix (``Fetch`` -> ``"fetch"``,
``HandReach`` -> ``"hand_reach"``, ``HandManipulate`` -> ``"hand"``); other ids are rejected
with a ``ValueError``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, DoubleToFloat, EnvBase, GymEnv, StepCounter, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from torchrl_hcg.envs.point_mass import PointMassGoalEnv, done_spec
from torchrl_hcg.envs.reset_state import ReplayableReset

__all__ = [
    "GOAL_TASKS",
    "GOAL_KEYS",
    "GoalGymEnv",
    "env_rng_state",
    "horizon",
    "make_goal_env",
    "set_env_rng_state",
    "task_family",
]

logger = logging.getLogger(__name__)

POINT_MASS_ID = "PointMassGoal-v0"

#: the observation keys every goal env must expose
GOAL_KEYS: tuple[str, str, str] = ("observation", "achieved_goal", "desired_goal")


def _hand_manipulate_ids() -> list[str]:
    touch = ("", "_BooleanTouchSensors", "_ContinuousTouchSensors")
    block_variants = ("RotateZ", "RotateParallel", "RotateXYZ", "")
    ids = [f"HandManipulateBlock{v}{t}-v1" for v in block_variants for t in touch]
    ids.append("HandManipulateBlockFull-v1")
    for obj in ("Egg", "Pen"):
        ids += [f"HandManipulate{obj}{v}{t}-v1" for v in ("Rotate", "") for t in touch]
        ids.append(f"HandManipulate{obj}Full-v1")
    return ids


#: known goal tasks (sparse-reward ids of gymnasium-robotics 1.4.2 and the point mass) -> family
GOAL_TASKS: dict[str, str] = {
    "FetchReach-v4": "fetch",
    "FetchPush-v4": "fetch",
    "FetchSlide-v4": "fetch",
    "FetchPickAndPlace-v4": "fetch",
    **{env_id: "hand" for env_id in _hand_manipulate_ids()},
    "HandReach-v3": "hand_reach",
    POINT_MASS_ID: "point_mass",
}

_PREFIX_FAMILIES: tuple[tuple[str, str], ...] = (
    ("Fetch", "fetch"),
    ("HandReach", "hand_reach"),
    ("HandManipulate", "hand"),
)

_REGISTERED = False


def _ensure_registered() -> None:
    """Register the gymnasium-robotics envs in this process (needed once per process)."""
    global _REGISTERED
    if _REGISTERED:
        return
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    _REGISTERED = True


def _known_tasks_msg() -> str:
    return ", ".join(GOAL_TASKS)


def _gym_spec(env_id: str):
    import gymnasium

    _ensure_registered()
    if env_id not in gymnasium.registry:
        raise ValueError(
            f"Unknown env id {env_id!r}: it is not registered in gymnasium. "
            f"Known goal tasks: {_known_tasks_msg()}."
        )
    return gymnasium.spec(env_id)


def _registered_kwargs(env_id: str) -> tuple[str, dict[str, Any]]:
    """Entry point (as a string) and a copy of the registered kwargs of a gymnasium id."""
    spec = _gym_spec(env_id)
    entry_point = spec.entry_point
    if not isinstance(entry_point, str):
        entry_point = f"{entry_point.__module__}:{entry_point.__qualname__}"
    return entry_point, dict(spec.kwargs or {})


def task_family(env_id: str) -> str:
    """Family of a goal task: ``"fetch"``, ``"hand"``, ``"hand_reach"`` or ``"point_mass"``.

    Ids of :data:`GOAL_TASKS` are looked up; other gymnasium ids are inferred from their
    prefix (``Fetch``, ``HandReach``, ``HandManipulate``).

    Raises:
        ValueError: if the id is unknown to gymnasium or no family can be inferred.

    Examples:
        >>> task_family("FetchPush-v4")
        'fetch'
        >>> task_family("PointMassGoal-v0")
        'point_mass'
    """
    if env_id in GOAL_TASKS:
        return GOAL_TASKS[env_id]
    _gym_spec(env_id)  # raises for an id gymnasium does not know
    for prefix, family in _PREFIX_FAMILIES:
        if env_id.startswith(prefix):
            return family
    raise ValueError(
        f"{env_id!r} is registered in gymnasium but is not a known goal task and its family "
        f"cannot be inferred from a prefix {[p for p, _ in _PREFIX_FAMILIES]}. "
        f"Known goal tasks: {_known_tasks_msg()}."
    )


def horizon(env_id: str) -> int:
    """Episode length ``T`` of a goal task (``max_episode_steps`` of the gymnasium registry).

    Examples:
        >>> horizon("FetchReach-v4")
        50
        >>> horizon("HandManipulateEgg-v1")
        100
        >>> horizon("PointMassGoal-v0")
        25
    """
    if env_id == POINT_MASS_ID:
        return PointMassGoalEnv.DEFAULT_HORIZON
    spec = _gym_spec(env_id)
    if spec.max_episode_steps is None:
        raise ValueError(
            f"{env_id!r} has no max_episode_steps in the gymnasium registry; pass "
            f"max_episode_steps explicitly."
        )
    return int(spec.max_episode_steps)


class _IsSuccessReader(default_info_dict_reader):
    """Reads ``info["is_success"]`` (a float 0/1 in gymnasium-robotics) as a bool ``[1]`` entry."""

    def __init__(self) -> None:
        super().__init__(
            ["is_success"],
            spec=Composite(is_success=Categorical(2, shape=(1,), dtype=torch.bool), shape=[]),
        )

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict.batch_size, 1)
        if "is_success" in info_dict:
            val = torch.as_tensor(info_dict["is_success"], device=tensordict.device)
            tensordict.set("is_success", (val != 0).reshape(shape))
        else:  # e.g. at reset
            tensordict.set(
                "is_success", torch.zeros(shape, dtype=torch.bool, device=tensordict.device)
            )
        return tensordict


class GoalGymEnv(ReplayableReset, EnvBase):
    """One or several gymnasium goal envs stepped in this process, with the library's key layout.

    The same entries, dtypes, shapes and values as ``GymEnv`` + ``DoubleToFloat`` +
    ``StepCounter`` (the layout of the module doc), written by one ``_step`` that converts the
    gymnasium outputs directly: no transforms, no info-dict reader, no per-key spec casts. The
    gymnasium envs see the same calls (``reset(seed=...)`` on :meth:`set_seed`, ``reset()``,
    ``step(action)`` with the float32 action) in the same order, so a single env gives the
    same episodes as the ``GymEnv`` composition for the same seed.

    With ``num_envs=None`` the env is unbatched (``batch_size=[]``); with ``num_envs=n`` it
    holds ``n`` envs (``batch_size=[n]``), stepped one after the other but seen by the policy as
    one batch, so a collector calls the policy once per step for all of them. Env ``i`` is
    seeded with the ``i``-th seed of TorchRL's ``seed_generator`` chain starting at ``seed``
    (the seeds a :class:`~torchrl.envs.SerialEnv` of single envs would get), and
    :meth:`set_seed` returns the seed after the last one. All envs of a goal task truncate at
    the same ``T``, so after a reset they stay aligned: every ``T`` steps all of them end an
    episode together.

    Args:
        env_id (str): a gymnasium-robotics goal task id.
        num_envs (int, optional): number of envs in the batch; ``None`` (default): one env,
            unbatched.
        max_episode_steps (int): the horizon ``T`` (gymnasium's ``TimeLimit`` and
            ``step_count`` truncation).
        device (torch.device or str, optional): device of the outputs. Defaults to cpu.
        **gym_kwargs: passed to ``gymnasium.make``.

    Examples:
        >>> env = GoalGymEnv("FetchReach-v4", num_envs=2, max_episode_steps=50)
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(50)
        >>> td.shape, bool(td["next", "truncated"][:, -1].all())
        (torch.Size([2, 50]), True)
        >>> env.close()
    """

    def __init__(
        self,
        env_id: str,
        *,
        num_envs: int | None = None,
        max_episode_steps: int,
        device: torch.device | str = "cpu",
        **gym_kwargs: Any,
    ) -> None:
        import gymnasium

        _ensure_registered()
        if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
            raise ValueError(f"num_envs must be None or a positive integer, got {num_envs!r}.")
        super().__init__(device=device, batch_size=torch.Size([] if num_envs is None else [num_envs]))
        self.env_id = env_id
        self.horizon = int(max_episode_steps)
        self.num_envs = 1 if num_envs is None else num_envs
        gym_kwargs = {"disable_env_checker": True, **gym_kwargs, "max_episode_steps": self.horizon}
        self._envs = [gymnasium.make(env_id, **gym_kwargs) for _ in range(self.num_envs)]
        self._env = self._envs[0]  # env_rng_state / set_env_rng_state read the first env's generator
        space = self._env.observation_space
        # a non-dict observation is what GymEnv names "observation"
        found = list(space.spaces) if isinstance(getattr(space, "spaces", None), dict) else ["observation"]
        if not all(key in found for key in GOAL_KEYS):
            self.close()
            raise ValueError(
                f"{env_id!r} is not a goal env: expected observation keys {list(GOAL_KEYS)}, found {found}."
            )
        # the gymnasium Dict space's key order (GymEnv's spec order)
        self._dims = {key: int(np.prod(space[key].shape)) for key in found if key in GOAL_KEYS}
        self._make_specs()
        self._steps = torch.zeros(self.num_envs, dtype=torch.int64)
        self._last: dict[str, np.ndarray] | None = None  # the current obs of every env (partial resets)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        bs, dev = self.batch_size, self.device
        act = self._env.action_space
        obs = {key: Unbounded(shape=(*bs, d), dtype=torch.float32, device=dev) for key, d in self._dims.items()}
        self.observation_spec = Composite(
            **obs,
            is_success=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            # the bounds of StepCounter's spec
            step_count=Bounded(0, torch.iinfo(torch.int64).max, shape=(*bs, 1), dtype=torch.int64, device=dev),
            shape=bs,
            device=dev,
        )
        self.action_spec = Bounded(
            low=torch.as_tensor(act.low, dtype=torch.float32).expand(*bs, *act.shape),
            high=torch.as_tensor(act.high, dtype=torch.float32).expand(*bs, *act.shape),
            shape=(*bs, *act.shape),
            dtype=torch.float32,
            device=dev,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=dev)
        self.done_spec = done_spec(bs, dev)

    # ------------------------------------------------------------------ conversion
    def _shaped(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(*self.batch_size, *x.shape[1:])

    def _obs_td(self, obs: list[dict], success: np.ndarray) -> dict[str, torch.Tensor]:
        out = {}
        for key in self._dims:
            # float64 -> float32 as DoubleToFloat does (Tensor.to rounds to nearest)
            arr = np.stack([o[key] for o in obs]) if self.num_envs > 1 else obs[0][key][None]
            out[key] = self._shaped(torch.from_numpy(np.ascontiguousarray(arr)).to(torch.float32))
        out["is_success"] = self._shaped(torch.from_numpy(success != 0).reshape(-1, 1))
        out["step_count"] = self._shaped(self._steps.unsqueeze(-1).clone())
        return out

    # ------------------------------------------------------------------ EnvBase API
    def _rng_state(self) -> list[dict]:
        return [env.unwrapped.np_random.bit_generator.state for env in self._envs]

    def _set_rng_state(self, state: list[dict]) -> None:
        if len(state) != len(self._envs):
            raise ValueError(f"a reset state of {len(state)} envs cannot be restored into {len(self._envs)} envs.")
        for env, s in zip(self._envs, state):
            env.unwrapped.np_random.bit_generator.state = s

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        self._snapshot_reset()  # a checkpoint after this reset can make it again (ReplayableReset)
        seed = kwargs.pop("seed", None)
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(-1).tolist()
        last = self._last
        obs = [None] * self.num_envs if last is None else list(last["obs"])
        success = np.zeros(self.num_envs) if last is None else last["success"].copy()
        seeds = _seed_chain(seed, self.num_envs)
        for i, env in enumerate(self._envs):
            if mask is not None and not mask[i] and obs[i] is not None:
                continue
            obs[i], _ = env.reset(seed=seeds[i]) if seed is not None else env.reset()
            success[i] = 0.0
            self._steps[i] = 0
        self._last = {"obs": obs, "success": success}
        out = self._obs_td(obs, success)
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().reshape(self.num_envs, -1).numpy()
        obs, rew = [None] * self.num_envs, np.empty(self.num_envs)
        term, trunc = np.empty(self.num_envs, dtype=bool), np.empty(self.num_envs, dtype=bool)
        success = np.zeros(self.num_envs)
        for i, env in enumerate(self._envs):
            obs[i], rew[i], term[i], trunc[i], info = env.step(action[i])
            success[i] = info.get("is_success", 0.0)
        self._steps += 1
        self._last = {"obs": obs, "success": success}
        out = self._obs_td(obs, success)
        terminated = torch.from_numpy(term).reshape(-1, 1)
        truncated = torch.from_numpy(trunc).reshape(-1, 1) | (self._steps.unsqueeze(-1) >= self.horizon)
        out.update(
            reward=self._shaped(torch.from_numpy(rew).to(torch.float32).reshape(-1, 1)),
            terminated=self._shaped(terminated),
            truncated=self._shaped(truncated),
            done=self._shaped(terminated | truncated),
        )
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seeds env ``i`` with the ``i``-th seed of the ``seed_generator`` chain from ``seed``
        (``reset(seed=...)``, as ``GymEnv`` does) and returns the seed after the last one."""
        self._set_seed(seed)
        if seed is None or static_seed:
            return seed
        return _seed_chain(seed, self.num_envs + 1)[-1]

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.reset(seed=seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in getattr(self, "_envs", []):
            env.close()
        self._envs = []
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # older EnvBase.close without the keyword
            super().close()


def _seed_chain(seed: int | None, n: int) -> list[int | None]:
    """``[seed, seed_generator(seed), ...]``: the seeds ``n`` envs seeded one after the other get."""
    seeds = [seed]
    for _ in range(n - 1):
        seeds.append(None if seeds[-1] is None else seed_generator(seeds[-1]))
    return seeds


def make_goal_env(
    env_id: str,
    *,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    from_pixels: bool = False,
    max_episode_steps: int | None = None,
    num_envs: int | None = None,
    **kwargs: Any,
) -> EnvBase:
    """Build a goal-conditioned env with the library's key layout (see the module doc).

    Robotics ids are made (after ``gymnasium.register_envs(gymnasium_robotics)``) as a
    :class:`GoalGymEnv`, which converts gymnasium's outputs in one step: ``info["is_success"]``
    as a bool ``is_success`` entry, float64 entries cast to float32, ``step_count`` added (and
    truncation at the horizon). It gives the same entries and values as
    :class:`torchrl.envs.GymEnv` + :class:`DoubleToFloat` + :class:`StepCounter`, which is
    still what ``from_pixels=True`` builds. ``"PointMassGoal-v0"`` returns a
    :class:`~torchrl_hcg.envs.PointMassGoalEnv`.

    Args:
        env_id (str): a goal task id, see :data:`GOAL_TASKS`.
        seed (int, optional): env seed.
        device (torch.device or str, optional): device of the env outputs. Defaults to cpu.
        from_pixels (bool, optional): also return ``pixels`` (robotics envs only).
        max_episode_steps (int, optional): horizon; defaults to the registered one.
        num_envs (int, optional): robotics ids: ``n`` envs batched in one :class:`GoalGymEnv`
            (``batch_size=[n]``, one policy call per step for all of them); ``None`` (default):
            one unbatched env. For the point mass use its ``batch_size`` keyword.
        **kwargs: passed to ``gym.make`` (robotics) or to :class:`PointMassGoalEnv`
            (e.g. ``batch_size``, ``tolerance``).

    Raises:
        ValueError: for an id unknown to gymnasium (the message lists the known goal tasks),
            an env whose observation is not a goal dict (the message names the keys expected
            and found), a goal env whose family cannot be inferred, or a dense reward.

    Examples:
        >>> env = make_goal_env("PointMassGoal-v0", seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "reward"].shape, td["next", "is_success"].dtype
        (torch.Size([3, 1]), torch.bool)
    """
    if env_id == POINT_MASS_ID:
        if from_pixels:
            raise ValueError(f"{POINT_MASS_ID} has no pixel rendering (from_pixels=True).")
        if num_envs is not None:
            kwargs.setdefault("batch_size", [num_envs])
        return PointMassGoalEnv(
            horizon=max_episode_steps or PointMassGoalEnv.DEFAULT_HORIZON,
            device=device,
            seed=seed,
            **kwargs,
        )

    _gym_spec(env_id)  # unknown id -> ValueError listing the known tasks
    family = GOAL_TASKS.get(env_id)
    T = int(max_episode_steps) if max_episode_steps is not None else horizon(env_id)

    gym_kwargs = dict(kwargs)
    if from_pixels:
        if num_envs is not None:
            raise ValueError("num_envs is not supported with from_pixels=True.")
        gym_kwargs.update(max_episode_steps=T, from_pixels=True, pixels_only=False)
        base = GymEnv(env_id, device=device, **gym_kwargs)
        found = list(base.observation_spec.keys())
        if not all(key in found for key in GOAL_KEYS):
            base.close()
            raise ValueError(
                f"{env_id!r} is not a goal env: expected observation keys {list(GOAL_KEYS)}, "
                f"found {found}."
            )
    else:
        base = GoalGymEnv(env_id, num_envs=num_envs, max_episode_steps=T, device=device, **gym_kwargs)
    if family is None:
        try:
            family = task_family(env_id)
        except ValueError:
            base.close()
            raise
        logger.info("%s is not in GOAL_TASKS; inferred family %r from its prefix.", env_id, family)
    _, reg_kwargs = _registered_kwargs(env_id)
    reward_type = {**reg_kwargs, **kwargs}.get("reward_type", "sparse")
    if reward_type != "sparse":
        base.close()
        raise ValueError(
            f"{env_id!r} has reward_type={reward_type!r}; only sparse (-1/0) goal tasks are "
            f"supported. Known goal tasks: {_known_tasks_msg()}."
        )

    if from_pixels:
        base.set_info_dict_reader(_IsSuccessReader())
        env = TransformedEnv(base, Compose(DoubleToFloat(), StepCounter(max_steps=T)))
    else:
        env = base
    if seed is not None:
        env.set_seed(seed)
    logger.debug("made goal env %s (family %s, horizon %d)", env_id, family, T)
    return env


def _rng_holder(env: EnvBase) -> tuple[str, Any]:
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    if isinstance(getattr(base, "rng", None), torch.Generator):
        return "torch", base.rng
    inner = getattr(base, "_env", None)
    if inner is not None and hasattr(getattr(inner, "unwrapped", None), "np_random"):
        return "numpy", inner.unwrapped.np_random
    raise TypeError(
        f"{type(base).__name__} has no known random generator: expected a torch.Generator ``rng`` "
        "(PointMassGoalEnv) or a gymnasium env with ``unwrapped.np_random`` (GymEnv)."
    )


def env_rng_state(env: EnvBase) -> dict[str, Any]:
    """The state of the generator that draws ``env``'s goals and initial states (the
    gymnasium env's ``np_random``, or :class:`PointMassGoalEnv`'s ``rng``), to store in a
    checkpoint; :func:`set_env_rng_state` restores it, so the next resets are those the
    env would have made. Raises ``TypeError`` for an env with neither generator.

    Examples:
        >>> env = make_goal_env("PointMassGoal-v0", seed=0)
        >>> state = env_rng_state(env)
        >>> g1 = env.reset()["desired_goal"]
        >>> set_env_rng_state(env, state)
        >>> bool((env.reset()["desired_goal"] == g1).all())
        True
    """
    kind, gen = _rng_holder(env)
    return {kind: gen.get_state() if kind == "torch" else gen.bit_generator.state}


def set_env_rng_state(env: EnvBase, state: dict[str, Any]) -> None:
    """Restores a state from :func:`env_rng_state` (of an env of the same kind)."""
    kind, gen = _rng_holder(env)
    if kind not in state:
        raise ValueError(f"an env RNG state of kind {list(state)} cannot be restored into a {kind} generator.")
    if kind == "torch":
        gen.set_state(state[kind])
    else:
        gen.bit_generator.state = state[kind]
