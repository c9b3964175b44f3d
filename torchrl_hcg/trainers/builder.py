"""Builds a trainer from a (hydra/OmegaConf or plain dict) config: envs, models, buffer, loss."""
from __future__ import annotations

import logging
import math
import random
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Compose, EnvBase

from torchrl_hcg.data import (
    ClusterSkewedGMM,
    HCGSampler,
    HERRelabel,
    HERSampler,
    NeighbourIndex,
    RelativeGoal,
    ReplayNeighbourIndex,
    make_episode_buffer,
)
from torchrl_hcg.envs import GOAL_TASKS, make_goal_env, make_reward_fn, task_family
from torchrl_hcg.envs import horizon as env_horizon
from torchrl_hcg.modules import GOAL_INPUTS, GaussianEpsilonExploration, make_goal_actor_critic
from torchrl_hcg.objectives.bounds import BOUND_MODES, FAMILIARITY_RULES
from torchrl_hcg.objectives.ddpg import PRECISIONS, GoalDDPGLoss, resolve_precision
from torchrl_hcg.objectives.hcg import NEIGHBOUR_DTYPES, HCGDDPGLoss, resolve_neighbour_dtype
from torchrl_hcg.trainers.ddpg import GoalDDPGTrainer, LoopConfig
from torchrl_hcg.trainers.hcg import P_VE_POINTS, HCGHook

logger = logging.getLogger(__name__)

#: replay kinds the recipe knows; each maps to a builder of (sampler, transform, loss, hooks)
REPLAY_KINDS: dict[str, Callable] = {}


def register_replay_kind(name: str):
    """Registers a builder ``fn(cfg, ctx) -> dict(sampler=, transform=, loss=, hooks=)``."""

    def deco(fn: Callable) -> Callable:
        REPLAY_KINDS[name] = fn
        return fn

    return deco


def _get(cfg: Any, dotted: str, default: Any = None) -> Any:
    node = cfg
    for part in dotted.split("."):
        if node is None:
            return default
        if isinstance(node, Mapping):
            node = node.get(part, None)
        else:
            node = getattr(node, part, None)
    return default if node is None else node


def _positive(cfg: Any, dotted: str, kind: type = int) -> None:
    value = _get(cfg, dotted)
    if value is None:
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"Config field {dotted} must be a positive number, got {value!r}.")
    if kind is int and int(value) != value:
        raise ValueError(f"Config field {dotted} must be an integer, got {value!r}.")


def validate_config(cfg: Any) -> None:
    """Fails fast with a message naming the bad field."""
    kind = _get(cfg, "replay.kind", "her")
    if kind not in REPLAY_KINDS:
        raise ValueError(f"Config field replay.kind={kind!r} is unknown; expected one of {sorted(REPLAY_KINDS)}.")
    for name in (
        "replay.size", "trainer.epochs", "trainer.cycles_per_epoch", "trainer.episodes_per_cycle",
        "trainer.batch_size", "trainer.test_episodes", "env.num_workers",
    ):
        _positive(cfg, name)
    for name in ("optim.actor_lr", "optim.critic_lr"):
        _positive(cfg, name, float)
    if (_get(cfg, "trainer.updates_per_cycle", 0) or 0) < 0:
        raise ValueError(
            f"Config field trainer.updates_per_cycle must be >= 0, got {_get(cfg, 'trainer.updates_per_cycle')}."
        )
    gamma = _get(cfg, "optim.gamma")
    if gamma is not None and not 0 < gamma < 1:
        raise ValueError(f"Config field optim.gamma must be in (0, 1), got {gamma}.")
    polyak = _get(cfg, "optim.polyak", 0.95)
    if not 0 <= polyak < 1:
        raise ValueError(f"Config field optim.polyak must be in [0, 1), got {polyak}.")
    name = _get(cfg, "env.name")
    if name is None:
        raise ValueError("Config field env.name is required.")
    try:
        if name not in GOAL_TASKS:
            # make_goal_env gives the precise message (non-goal env or unknown id)
            make_goal_env(name).close()
        T = env_horizon(name)
    except ValueError as err:
        raise ValueError(f"Config field env.name={name!r}: {err}") from err
    size = int(_get(cfg, "replay.size", 1_000_000))
    if size < T:
        raise ValueError(f"Config field replay.size={size} must hold at least one episode (T={T}).")
    batch = int(_get(cfg, "trainer.batch_size", 256))
    if batch > size:
        raise ValueError(f"Config field trainer.batch_size={batch} is larger than replay.size={size}.")
    goal_input = _get(cfg, "model.goal_input", "absolute")
    if goal_input not in GOAL_INPUTS:
        raise ValueError(
            f"Config field model.goal_input={goal_input!r} is unknown; expected one of {list(GOAL_INPUTS)}."
        )
    min_nb = _get(cfg, "hcg.min_neighbours", 1)
    if not isinstance(min_nb, int) or isinstance(min_nb, bool) or min_nb < 1:
        raise ValueError(f"Config field hcg.min_neighbours must be an integer >= 1, got {min_nb!r}.")
    points = _get(cfg, "hcg.max_index_points", None)
    if points is not None and points != "all" and (
        not isinstance(points, int) or isinstance(points, bool) or points <= 0
    ):
        raise ValueError(
            f"Config field hcg.max_index_points={points!r} is not allowed; expected a positive integer, "
            f"null or 'all' (the whole buffer)."
        )
    pool_candidates = _get(cfg, "hcg.pool_candidates", None)
    if pool_candidates is not None and (
        not isinstance(pool_candidates, int) or isinstance(pool_candidates, bool) or pool_candidates < 0
    ):
        raise ValueError(f"Config field hcg.pool_candidates={pool_candidates!r} must be an integer >= 0.")
    weight = _get(cfg, "hcg.state_weight", None)
    if weight is not None and weight != "balanced" and (
        not isinstance(weight, (int, float)) or isinstance(weight, bool) or weight < 0
    ):
        raise ValueError(f"Config field hcg.state_weight must be a number >= 0 or 'balanced', got {weight!r}.")
    for field, allowed in (
        ("hcg.bound_mode", BOUND_MODES),
        ("hcg.familiarity", FAMILIARITY_RULES),
        ("cher.lambda_reset", CHER_LAMBDA_RESETS),
        ("hcg.neighbour_dtype", NEIGHBOUR_DTYPES),
        ("hcg.p_ve_points", P_VE_POINTS),
        ("hcg.candidate_pool", ("future", "pool")),  # torchrl_hcg.data.hcg_sampler.CANDIDATE_POOLS
    ):
        value = _get(cfg, field, allowed[0])
        if value not in allowed:
            raise ValueError(f"Config field {field}={value!r} is unknown; expected one of {list(allowed)}.")
    _positive(cfg, "trainer.eval_envs")
    eval_envs = int(_get(cfg, "trainer.eval_envs", 1))
    test_episodes = int(_get(cfg, "trainer.test_episodes", 10))
    if test_episodes % eval_envs:
        raise ValueError(
            f"Config field trainer.test_episodes={test_episodes} must be a multiple of trainer.eval_envs={eval_envs}."
        )
    eval_seed = _get(cfg, "trainer.eval_seed", None)
    if eval_seed is not None and (not isinstance(eval_seed, int) or isinstance(eval_seed, bool) or eval_seed < 0):
        raise ValueError(f"Config field trainer.eval_seed must be null or an integer >= 0, got {eval_seed!r}.")
    for field, allowed in (
        ("optim.precision", PRECISIONS),
        ("optim.fused", ("auto", True, False)),
        ("optim.compile", (False, True)),
        ("optim.sample_block", (False, True)),
    ):
        value = _get(cfg, field, None)
        if value is not None and not any(value is a or (isinstance(a, str) and value == a) for a in allowed):
            raise ValueError(f"Config field {field}={value!r} is unknown; expected one of {list(allowed)}.")
    # choices every replay kind reads or not (a misspelt one must not pass silently), and the
    # fields read only after the run folder is opened: checked here, before any file is touched
    from collections.abc import Sequence

    from torchrl_hcg.data.her import STRATEGIES
    from torchrl_hcg.utils.run_logger import BACKENDS, WANDB_MODES

    for field, allowed in (
        ("replay.strategy", STRATEGIES),
        ("replay.storage", ("tensor", "memmap")),
        ("logger.wandb_mode", WANDB_MODES),
    ):
        value = _get(cfg, field, allowed[0])
        if value not in allowed:
            raise ValueError(f"Config field {field}={value!r} is unknown; expected one of {list(allowed)}.")
    backends = _get(cfg, "logger.backends", None)
    if backends is not None:
        if isinstance(backends, str) or not isinstance(backends, Sequence):
            raise ValueError(f"Config field logger.backends={backends!r} must be a list, any of {list(BACKENDS)}.")
        unknown = [b for b in backends if b not in BACKENDS]
        if unknown:
            raise ValueError(
                f"Config field logger.backends={list(backends)!r}: {unknown} unknown; expected any of {list(BACKENDS)}."
            )
    hidden = _get(cfg, "model.hidden", None)
    if hidden is not None and (
        isinstance(hidden, str)
        or not isinstance(hidden, Sequence)
        or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden)
    ):
        raise ValueError(f"Config field model.hidden={hidden!r} must be a list of positive integers, e.g. [256, 256].")
    alpha = _get(cfg, "hcg.alpha", None)
    if alpha is not None and (not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not -1 <= alpha <= 0):
        raise ValueError(f"Config field hcg.alpha={alpha!r} must be a number in [-1, 0].")
    every = _get(cfg, "trainer.checkpoint_every", None)
    if every is not None and (not isinstance(every, int) or isinstance(every, bool) or every < 0):
        raise ValueError(f"Config field trainer.checkpoint_every={every!r} must be an integer >= 0 (0: none).")
    overwrite = _get(cfg, "overwrite", None)
    if overwrite is not None and not isinstance(overwrite, bool):
        raise ValueError(f"Config field overwrite={overwrite!r} must be true or false.")
    resume = _get(cfg, "resume", None)
    if resume is not None and not isinstance(resume, (str, Path)):
        raise ValueError(f"Config field resume={resume!r} must be null, auto or the path of a run folder.")
    workers = int(_get(cfg, "env.num_workers", 1))
    per_cycle = int(_get(cfg, "trainer.episodes_per_cycle", 2))
    if per_cycle % workers:
        raise ValueError(
            f"Config field trainer.episodes_per_cycle={per_cycle} must be a multiple of env.num_workers={workers}."
        )
    per_worker = _get(cfg, "env.envs_per_worker", 1)
    if not isinstance(per_worker, int) or isinstance(per_worker, bool) or per_worker < 1:
        raise ValueError(f"Config field env.envs_per_worker={per_worker!r} must be a positive integer (1: unbatched).")
    if per_cycle % (workers * per_worker):
        raise ValueError(
            f"Config field env.envs_per_worker={per_worker}: trainer.episodes_per_cycle={per_cycle} must be a "
            f"multiple of env.num_workers * env.envs_per_worker = {workers * per_worker}."
        )


EVAL_SEED_OFFSET = 10_000  # the evaluation env of a run with seed s is seeded s + 10_000


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _env_factory(
    name: str, seed: int, device: str, kwargs: Mapping | None = None, num_envs: int | None = None
) -> Callable[[], EnvBase]:
    kwargs = dict(kwargs or {})

    def make() -> EnvBase:
        if num_envs is None:
            return make_goal_env(name, seed=seed, device=device, **kwargs)
        return make_goal_env(name, seed=seed, device=device, num_envs=num_envs, **kwargs)

    return make


class _DirectPolicy(TensorDictModuleBase):
    """The collector's view of a policy: the same modules, called without TensorDict dispatch.

    For each plain :class:`~tensordict.nn.TensorDictModule` of ``policy`` (itself, or the
    modules of a :class:`~tensordict.nn.TensorDictSequential`) it reads the ``in_keys``, calls
    the wrapped ``nn.Module`` and writes the ``out_keys``; any other module (e.g. the
    exploration) is called as usual. The computation, and so every random draw, is the same as
    ``policy(td)``; what goes is tensordict's per-call overhead (argument dispatch, and a
    ``TensorDict.from_any`` per output that looks pandas up with ``importlib`` each time), about
    half a millisecond per step on a 2-core Xeon. The parameters are ``policy``'s own.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> policy = TensorDictSequential(TensorDictModule(torch.nn.Linear(3, 2), ["obs"], ["action"]))
        >>> td = TensorDict({"obs": torch.ones(3)}, [])
        >>> bool((_DirectPolicy(policy)(td.clone())["action"] == policy(td.clone())["action"]).all())
        True
    """

    def __init__(self, policy: TensorDictModuleBase) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        mods = list(policy.module) if isinstance(policy, TensorDictSequential) else [policy]
        self._steps = [
            (m.module, list(m.in_keys), list(m.out_keys)) if _is_plain_module(m) else (m, None, None) for m in mods
        ]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for module, in_keys, out_keys in self._steps:
            if in_keys is None:
                tensordict = module(tensordict)
                continue
            out = module(*(tensordict.get(k) for k in in_keys))
            if len(out_keys) == 1:
                tensordict.set(out_keys[0], out)
            else:
                for key, value in zip(out_keys, out):
                    tensordict.set(key, value)
        return tensordict


def _is_plain_module(module: Any) -> bool:
    """A TensorDictModule whose call is exactly ``out_keys <- module.module(*in_keys)``."""
    return (
        type(module) is TensorDictModule
        and module.method is None
        and not module.method_kwargs
        and module.inplace is True
        and getattr(module, "_kwargs", None) is None  # in_keys given as a list, not as keyword names
        and "_" not in module.out_keys
        and not module._forward_hooks
        and not module._forward_pre_hooks
    )


def make_collector(
    env_fn: Callable[[], EnvBase],
    policy: Any,
    frames_per_batch: int,
    num_workers: int,
    seed: int,
    *,
    direct_policy: bool = True,
):
    """A TorchRL collector: in-process for one worker, ``MultiSyncCollector`` for several.

    ``env_fn`` may build a batched env (``batch_size=[n]``, e.g. ``make_goal_env(...,
    num_envs=n)``): the policy is then called once per step for its ``n`` envs, and with
    ``frames_per_batch`` a multiple of ``n * T`` each batch holds whole episodes (all envs of a
    goal task truncate together at ``T``). ``direct_policy`` calls the policy's plain
    TensorDictModules without TensorDict dispatch (:class:`_DirectPolicy`, the same
    computation and draws).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_hcg.envs import make_goal_env
        >>> env_fn = lambda: make_goal_env("PointMassGoal-v0", seed=0)
        >>> policy = TensorDictModule(lambda g: g.clamp(-1, 1), ["desired_goal"], ["action"])
        >>> collector = make_collector(env_fn, policy, frames_per_batch=50, num_workers=1, seed=0)
        >>> next(iter(collector)).shape
        torch.Size([50])
        >>> collector.shutdown()
    """
    from torchrl.collectors import Collector, MultiSyncCollector

    if direct_policy and isinstance(policy, TensorDictModuleBase):
        policy = _DirectPolicy(policy)
    if num_workers == 1:
        collector = Collector(
            env_fn, policy, frames_per_batch=frames_per_batch, total_frames=-1, auto_register_policy_transforms=False
        )
    else:
        collector = MultiSyncCollector(
            [env_fn] * num_workers, policy, frames_per_batch=frames_per_batch, total_frames=-1, cat_results="stack",
            auto_register_policy_transforms=False,
        )
    collector.set_seed(seed)
    return collector


def build_trainer(
    cfg: Any,
    *,
    run_dir: str | Path | None = None,
    run_logger: Any = None,
    on_cycle: Callable | None = None,
    on_epoch: Callable | None = None,
) -> GoalDDPGTrainer:
    """Wires envs, networks, the replay kind, the loss and the loop from ``cfg``.

    Examples:
        >>> cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"size": 2000},
        ...        "model": {"hidden": [32, 32]},
        ...        "trainer": {"epochs": 1, "cycles_per_epoch": 1, "updates_per_cycle": 2,
        ...                    "batch_size": 16, "test_episodes": 1}}
        >>> trainer = build_trainer(cfg)
        >>> trainer.train()[-1]["env_steps"]
        50
    """
    validate_config(cfg)
    seed = int(_get(cfg, "seed", 0))
    seed_everything(seed)
    device = _get(cfg, "device", "cpu")
    name = _get(cfg, "env.name")
    env_kwargs = dict(_get(cfg, "env.kwargs", {}) or {})
    T = int(env_kwargs.get("max_episode_steps") or env_horizon(name))
    env_fn = _env_factory(name, seed, device, env_kwargs)
    probe = env_fn()
    spec = probe.observation_spec
    obs_dim = spec["observation"].shape[-1]
    goal_dim = spec["desired_goal"].shape[-1]
    action_spec = probe.action_spec
    action_dim = action_spec.shape[-1]
    max_action = float(action_spec.space.high.max())
    probe.close()

    gamma = _get(cfg, "optim.gamma") or 1.0 - 1.0 / T
    actor, critic, normalizer = make_goal_actor_critic(
        obs_dim,
        goal_dim,
        action_dim,
        hidden=tuple(_get(cfg, "model.hidden", (256, 256, 256))),
        max_action=max_action,
        goal_input=_get(cfg, "model.goal_input", "absolute"),
        norm_eps=_get(cfg, "model.norm_eps", 0.01),
        norm_clip=_get(cfg, "model.norm_clip", 5.0),
        clip_obs=_get(cfg, "model.clip_obs", 200.0),
    )
    reward_fn = make_reward_fn(name, **env_kwargs)
    ctx = {
        "actor": actor,
        "critic": critic,
        "normalizer": normalizer,
        "reward_fn": reward_fn,
        "gamma": gamma,
        "horizon": T,
        "max_action": max_action,
        "obs_dim": obs_dim,
        "goal_dim": goal_dim,
        "seed": seed,
    }
    parts = REPLAY_KINDS[_get(cfg, "replay.kind", "her")](cfg, ctx)
    precision = str(_get(cfg, "optim.precision", "fp32"))
    matmul_dtype = resolve_precision(precision)
    parts["loss"].set_precision(matmul_dtype)
    compile_update = bool(_get(cfg, "optim.compile", False))
    fused = _get(cfg, "optim.fused", "auto")
    # auto: fused Adam wherever the update is not the exact fp32 recipe anyway (bf16 or compiled)
    fused = (matmul_dtype is torch.bfloat16 or compile_update) if fused == "auto" else bool(fused)
    logger.info("update: matmuls in %s (optim.precision=%s), fused Adam %s, compile %s",
                matmul_dtype, precision, fused, compile_update)
    generator = torch.Generator().manual_seed(seed)
    size = int(_get(cfg, "replay.size", 1_000_000))
    rb = make_episode_buffer(
        capacity=size,
        horizon=T,
        sampler=parts["sampler"],
        transform=parts["transform"],
        batch_size=int(_get(cfg, "trainer.batch_size", 256)),
        storage=_get(cfg, "replay.storage", "tensor"),
        scratch_dir=(
            str(Path(run_dir) / "replay_memmap")
            if run_dir is not None and _get(cfg, "replay.storage") == "memmap"
            else None
        ),
        generator=generator,
    )
    exploration = GaussianEpsilonExploration(
        noise_eps=_get(cfg, "explore.noise_eps", 0.2),
        random_eps=_get(cfg, "explore.random_eps", 0.3),
        max_action=max_action,
    )
    behaviour = TensorDictSequential(actor, exploration)
    loop = LoopConfig(
        epochs=int(_get(cfg, "trainer.epochs", 50)),
        cycles_per_epoch=int(_get(cfg, "trainer.cycles_per_epoch", 50)),
        episodes_per_cycle=int(_get(cfg, "trainer.episodes_per_cycle", 2)),
        updates_per_cycle=int(_get(cfg, "trainer.updates_per_cycle", 40)),
        batch_size=int(_get(cfg, "trainer.batch_size", 256)),
        test_episodes=int(_get(cfg, "trainer.test_episodes", 10)),
        checkpoint_every=int(_get(cfg, "trainer.checkpoint_every", 1)),
    )
    workers = int(_get(cfg, "env.num_workers", 1))
    per_worker = int(_get(cfg, "env.envs_per_worker", 1))
    # envs_per_worker > 1: one batched env per worker (one policy call per step for all)
    collector_env_fn = env_fn if per_worker == 1 else _env_factory(name, seed, device, env_kwargs, per_worker)
    collector = make_collector(collector_env_fn, behaviour, loop.episodes_per_cycle * T, workers, seed)
    eval_env = make_eval_env(name, seed, device, env_kwargs, int(_get(cfg, "trainer.eval_envs", 1)),
                             _get(cfg, "trainer.eval_seed", None))
    return GoalDDPGTrainer(
        collector=collector,
        replay_buffer=rb,
        loss=parts["loss"],
        normalizer=normalizer,
        eval_env=eval_env,
        policy=actor,
        horizon=T,
        config=loop,
        polyak=float(_get(cfg, "optim.polyak", 0.95)),
        actor_lr=float(_get(cfg, "optim.actor_lr", 1e-3)),
        critic_lr=float(_get(cfg, "optim.critic_lr", 1e-3)),
        run_logger=run_logger,
        run_dir=run_dir,
        on_cycle=on_cycle,
        on_epoch=on_epoch,
        hooks=parts.get("hooks", []),
        seed=seed,
        eval_seed=_get(cfg, "trainer.eval_seed", None),
        fused=fused,
        sample_block=bool(_get(cfg, "optim.sample_block", False)),
        compile=compile_update,
    )


def make_eval_env(
    name: str, seed: int, device: str, kwargs: Mapping | None = None, num_envs: int = 1, eval_seed: int | None = None
) -> EnvBase:
    """The evaluation env: one env seeded ``seed + EVAL_SEED_OFFSET`` (its generator runs on
    across evaluations), or with ``eval_seed`` set, envs seeded from ``eval_seed`` alone, so
    every method and seed is evaluated on the same episodes. ``num_envs > 1`` batches them in
    one env of ``batch_size [num_envs]`` (``make_goal_env(num_envs=...)``: one policy call per
    step for all)."""
    base = seed + EVAL_SEED_OFFSET if eval_seed is None else int(eval_seed)
    return _env_factory(name, base, device, kwargs, None if num_envs == 1 else num_envs)()


def _ddpg_loss(cfg: Any, ctx: dict, cls: type = GoalDDPGLoss, index: Any = None, **kwargs) -> GoalDDPGLoss:
    nets = (ctx["actor"], ctx["critic"]) if index is None else (ctx["actor"], ctx["critic"], index)
    return cls(
        *nets,
        gamma=ctx["gamma"],
        action_l2=float(_get(cfg, "optim.action_l2", 1.0)),
        max_action=ctx["max_action"],
        clip_return=bool(_get(cfg, "optim.clip_return", True)),
        **kwargs,
    )


@register_replay_kind("her")
def _her(cfg: Any, ctx: dict) -> dict:
    sampler = HERSampler(
        strategy=_get(cfg, "replay.strategy", "future"),
        replay_k=float(_get(cfg, "replay.replay_k", 4)),
    )
    return _her_parts(cfg, ctx, sampler)


def balanced_state_weight(obs_dim: int, goal_dim: int) -> float:
    """``l`` of Eq. 3 that weighs its two terms alike on normalised features: for two
    independent states with unit-variance features, ``E||s - s'||^2 = 2 d_s`` and
    ``E||g~ - g~'||^2 = 2 d_g``, so ``l = sqrt(d_g / d_s)`` gives both norms the same scale
    (``hcg.state_weight=balanced``; 0.35 for Fetch Push's 25-d state and 3-d goal).

    Examples:
        >>> round(balanced_state_weight(25, 3), 3)
        0.346
    """
    return math.sqrt(goal_dim / obs_dim)


@register_replay_kind("hcg")
def _hcg(cfg: Any, ctx: dict) -> dict:
    """HCG: the neighbour index, the curriculum sampler and the lower-bound target, each
    switchable (``hcg.curriculum``, ``hcg.lower_bound``, ``hcg.relative_goals``)."""
    h = lambda key, default: _get(cfg, f"hcg.{key}", default)  # noqa: E731
    seed = ctx["seed"]
    # unset keys keep the documented defaults of NeighbourIndex
    index_keys = {
        "state_weight": float, "num_clusters": int, "num_neighbours": int, "radius": float,
        "candidate_factor": int, "flat_max_size": int, "ivf_nlist": int, "ivf_nprobe": int,
    }
    index_kwargs = {k: h(k, None) for k in index_keys if h(k, None) is not None}
    if index_kwargs.get("state_weight") == "balanced":
        index_kwargs["state_weight"] = balanced_state_weight(ctx["obs_dim"], ctx["goal_dim"])
        logger.info("hcg.state_weight=balanced: l = sqrt(%d/%d) = %.3f", ctx["goal_dim"], ctx["obs_dim"],
                    index_kwargs["state_weight"])
    nn_index = NeighbourIndex(seed=seed, **{k: index_keys[k](v) for k, v in index_kwargs.items()})
    # hcg.max_index_points: an int, or an explicit null / "all" = the whole buffer (unset: 100,000)
    h_node = _get(cfg, "hcg", None)
    max_points = h("max_index_points", 100_000)
    if max_points == "all" or (
        isinstance(h_node, Mapping) and "max_index_points" in h_node and h_node["max_index_points"] is None
    ):
        max_points = None
    index = ReplayNeighbourIndex(
        ctx["normalizer"],
        nn_index,
        max_points=None if max_points is None else int(max_points),
        hindsight_fraction=float(h("hindsight_fraction", 0.5)),
        goal_space="relative" if h("relative_goals", True) else "absolute",
        generator=torch.Generator().manual_seed(seed + 1),
    )
    replay_k = float(_get(cfg, "replay.replay_k", 4))
    if h("curriculum", True):
        sampler = HCGSampler(
            index,
            replay_k=replay_k,
            num_candidates=int(h("num_candidates", 8)),
            candidate_pool=str(h("candidate_pool", "future")),
            pool_candidates=int(h("pool_candidates", 8)),
            curriculum=ClusterSkewedGMM(alpha=float(h("alpha", -0.5))),
        )
    else:
        sampler = HERSampler("future", replay_k=replay_k)
    dtype_name = str(h("neighbour_dtype", "auto"))
    dtype = resolve_neighbour_dtype(dtype_name)
    logger.info("HCG neighbours' forward passes in %s (hcg.neighbour_dtype=%s)", dtype, dtype_name)
    loss = _ddpg_loss(
        cfg,
        ctx,
        cls=HCGDDPGLoss,
        index=index,
        lipschitz=float(h("lipschitz", 5.0)),
        eps2=float(h("eps2", 1.0)),
        bound_mode=str(h("bound_mode", "replace")),
        familiarity=str(h("familiarity", "threshold")),
        min_neighbours=int(h("min_neighbours", 1)),
        use_bound=bool(h("lower_bound", True)),
        neighbour_dtype=dtype,
    )
    hook = HCGHook(
        index,
        sampler if isinstance(sampler, HCGSampler) else None,
        loss,
        rebuild_every=int(h("rebuild_every", 50)),
        curriculum_every=int(h("curriculum_every", 10)),
        validity_points=int(h("validity_points", 4096)),
        p_ve_points=str(h("p_ve_points", "all")),
        generator=torch.Generator().manual_seed(seed + 2),
    )
    return {
        "sampler": sampler,
        "transform": Compose(HERRelabel(ctx["reward_fn"], sampler=sampler), RelativeGoal()),
        "loss": loss,
        "hooks": [hook],
    }


def _her_parts(cfg: Any, ctx: dict, sampler: HERSampler) -> dict:
    return {
        "sampler": sampler,
        "transform": Compose(HERRelabel(ctx["reward_fn"], sampler=sampler), RelativeGoal()),
        "loss": _ddpg_loss(cfg, ctx),
        "hooks": [],
    }


#: ``cher.lambda_reset``: λ's learning step runs on all training (``never``) or restarts every
#: epoch (``epoch``, as the CHER code does)
CHER_LAMBDA_RESETS = ("never", "epoch")

#: ``ebp.energy``: the trajectory energy of EBP, or one equal energy for every episode (the
#: degenerate setting that must reproduce HER batch for batch, ``tests/test_equivalence.py``)
EBP_ENERGIES = ("trajectory", "constant")


def _constant_energy(trajectories: torch.Tensor) -> torch.Tensor:
    return torch.ones(trajectories.shape[0], dtype=torch.float64)


@register_replay_kind("ebp")
def _ebp(cfg: Any, ctx: dict) -> dict:
    """HER with Energy-Based Prioritization (Zhao & Tresp, 2018): episodes drawn by
    trajectory energy, then HER future relabelling."""
    from torchrl_hcg.data.ebp import EBPSampler

    name = _get(cfg, "env.name")
    # FetchReach's achieved goal is the gripper, not an object: EBP defines no energy there
    family = "fetch_reach" if str(name).startswith("FetchReach") else task_family(name)
    energy = str(_get(cfg, "ebp.energy", "trajectory"))
    if energy not in EBP_ENERGIES:
        raise ValueError(f"Config field ebp.energy={energy!r} is unknown; expected one of {list(EBP_ENERGIES)}.")
    try:
        sampler = EBPSampler(
            family,
            energy_fn=_constant_energy if energy == "constant" else None,
            clip_energy=_get(cfg, "ebp.clip_energy", 0.5),
            temperature=float(_get(cfg, "ebp.temperature", 1.0)),
            replay_k=float(_get(cfg, "replay.replay_k", 4)),
        )
    except ValueError as err:
        raise ValueError(f"Config field replay.kind='ebp' with env.name={name!r}: {err}") from err
    return _her_parts(cfg, ctx, sampler)


@register_replay_kind("cher")
def _cher(cfg: Any, ctx: dict) -> dict:
    """Curriculum-guided HER (Fang et al., 2019): candidates with future goals, a subset
    kept by greedy diversity minus lambda * proximity."""
    from torchrl_hcg.data.cher import CHERSampler

    sampler = CHERSampler(
        replay_k=float(_get(cfg, "replay.replay_k", 4)),
        num_candidates=int(_get(cfg, "cher.num_candidates", 128)),
        num_selected=int(_get(cfg, "cher.num_selected", 64)),
        num_neighbours=int(_get(cfg, "cher.num_neighbours", 5)),
        lambda_growth=float(_get(cfg, "cher.lambda_growth", 1e-4)),
        lambda_reset_every=(
            int(_get(cfg, "trainer.cycles_per_epoch", 50)) * int(_get(cfg, "trainer.updates_per_cycle", 40))
            if _get(cfg, "cher.lambda_reset", "never") == "epoch" else None
        ),
        stochastic=bool(_get(cfg, "cher.stochastic", True)),
        subset_size=_get(cfg, "cher.subset_size", None),
        symmetric=bool(_get(cfg, "cher.symmetric", True)),
        self_similarity=bool(_get(cfg, "cher.self_similarity", True)),
        grouped=bool(_get(cfg, "cher.grouped", True)),
    )
    return _her_parts(cfg, ctx, sampler)
