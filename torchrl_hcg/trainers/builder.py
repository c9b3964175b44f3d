"""Builds a trainer from a (hydra/OmegaConf or plain dict) config: envs, models, buffer, loss."""
from __future__ import annotations

import copy
import logging
import math
import random
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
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
from torchrl_hcg.modules import GaussianEpsilonExploration, make_goal_actor_critic
from torchrl_hcg.objectives import bounds
from torchrl_hcg.objectives.ddpg import GoalDDPGLoss, resolve_precision
from torchrl_hcg.objectives.hcg import HCGDDPGLoss, resolve_neighbour_dtype
from torchrl_hcg.trainers.config import merge_config, resolve_device
from torchrl_hcg.trainers.ddpg import GoalDDPGTrainer, LoopConfig
from torchrl_hcg.trainers.hcg import HCGHook
from torchrl_hcg.trainers.overlap import ENDLESS_FRAMES, has_ray, ray_init_config

logger = logging.getLogger(__name__)

#: replay kinds the recipe knows; each maps to a builder of (sampler, transform, loss, hooks)
REPLAY_KINDS: dict[str, Callable] = {}


def register_replay_kind(name: str):
    """Registers a builder ``fn(cfg, ctx) -> dict(sampler=, transform=, loss=, hooks=)``."""

    def deco(fn: Callable) -> Callable:
        REPLAY_KINDS[name] = fn
        return fn

    return deco


def validate_config(cfg: Any) -> DictConfig:
    """The config on top of the schema's defaults (:func:`~torchrl_hcg.trainers.config.merge_config`:
    types, choices and ranges of every field), then the checks that span fields or need the
    env; fails fast, before anything is built or written, with a message naming the dotted
    field, its value and what is allowed. Returns the merged config.

    Examples:
        >>> validate_config({"env": {"name": "PointMassGoal-v0"}}).trainer.batch_size
        256
        >>> try:
        ...     validate_config({"env": {"name": "PointMassGoal-v0", "num_workers": 3}})
        ... except ValueError as err:
        ...     print(err)
        Config field trainer.episodes_per_cycle=2 must be a multiple of env.num_workers=3.
    """
    cfg = merge_config(cfg)
    kind = cfg.replay.kind
    if kind not in REPLAY_KINDS:
        raise ValueError(f"Config field replay.kind={kind!r} is unknown; expected one of {sorted(REPLAY_KINDS)}.")
    name = cfg.env.name
    try:
        if name not in GOAL_TASKS:
            # make_goal_env gives the precise message (non-goal env or unknown id)
            make_goal_env(name).close()
        T = env_horizon(name)
    except ValueError as err:
        raise ValueError(f"Config field env.name={name!r}: {err}") from err
    if cfg.replay.storage == "memmap" and resolve_device(cfg.device).type != "cpu":
        raise ValueError(
            f"Config field replay.storage='memmap' with device={cfg.device!r}: TorchRL's memmap storage lives on the "
            "cpu; use replay.storage=tensor (the buffer in GPU memory) or device=cpu."
        )
    size, batch = cfg.replay.size, cfg.trainer.batch_size
    if size < T:
        raise ValueError(f"Config field replay.size={size} must hold at least one episode (T={T}).")
    if batch > size:
        raise ValueError(f"Config field trainer.batch_size={batch} is larger than replay.size={size}.")
    if kind == "hcg" and cfg.hcg.eps2 is None:
        tied_eps2(cfg.hcg.lipschitz, cfg.hcg.radius)  # refuses L * eps1 = 0 before anything is built
    t = cfg.trainer
    if t.test_episodes % t.eval_envs:
        raise ValueError(
            f"Config field trainer.test_episodes={t.test_episodes} must be a multiple of "
            f"trainer.eval_envs={t.eval_envs}."
        )
    if cfg.replay.actual_fraction and kind not in ("her", "hcg"):
        raise ValueError(
            f"Config field replay.actual_fraction={cfg.replay.actual_fraction} applies to replay.kind=her and hcg "
            f"only; replay.kind={kind!r} allows 0."
        )
    if cfg.replay.actual_fraction and kind == "hcg" and cfg.hcg.candidate_pool == "pool":
        raise ValueError(
            f"Config field replay.actual_fraction={cfg.replay.actual_fraction} needs hcg.candidate_pool=future; "
            "hcg.candidate_pool=pool already draws stored goals (hcg.pool_candidates) and allows 0."
        )
    if kind == "hcg" and cfg.hcg.lower_bound and cfg.hcg.diagnose_every != 1:
        raise ValueError(
            f"Config field hcg.diagnose_every={cfg.hcg.diagnose_every} needs hcg.lower_bound=false (the bound needs "
            "Eq. 6's terms at every step); hcg.lower_bound=true allows 1."
        )
    workers, per_worker, per_cycle = cfg.env.num_workers, cfg.env.envs_per_worker, t.episodes_per_cycle
    if per_cycle % workers:
        raise ValueError(
            f"Config field trainer.episodes_per_cycle={per_cycle} must be a multiple of env.num_workers={workers}."
        )
    if per_cycle % (workers * per_worker):
        raise ValueError(
            f"Config field env.envs_per_worker={per_worker}: trainer.episodes_per_cycle={per_cycle} must be a "
            f"multiple of env.num_workers * env.envs_per_worker = {workers * per_worker}."
        )
    env = cfg.env
    if env.ray_address is not None and env.backend != "ray":
        raise ValueError(
            f"Config field env.ray_address={env.ray_address!r} is for env.backend=ray "
            f"(got env.backend={env.backend!r})."
        )
    if env.backend == "ray":
        if not has_ray():
            raise ValueError(
                "Config field env.backend='ray' needs the ray package: pip install 'torchrl-hcg[distributed]'."
            )
        if resolve_device(cfg.device).type != "cpu":
            raise ValueError(
                f"Config field env.backend='ray' with device={cfg.device!r}: the Ray collectors run the policy on "
                "their machines' cpus and a learner on a GPU with them is not supported yet; use device=cpu."
            )
    return cfg


EVAL_SEED_OFFSET = 10_000  # the evaluation env of a run with seed s is seeded s + 10_000
#: the envs' device whatever ``cfg.device`` is: MuJoCo steps on the cpu
ENV_DEVICE = "cpu"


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


def collector_devices(device: torch.device | str | None) -> dict[str, torch.device]:
    """The device arguments of a TorchRL collector whose envs run on the cpu and whose
    policy runs on ``device`` (the learner's): observations are moved to the policy's device,
    actions back to the envs', and the collected steps are stored on ``device``. A cpu (or
    ``None``) device gives none: TorchRL's defaults keep everything where it is, as before
    the device field existed.

    Examples:
        >>> collector_devices("cpu")
        {}
        >>> {k: str(v) for k, v in collector_devices("cuda:1").items()}
        {'env_device': 'cpu', 'policy_device': 'cuda:1', 'storing_device': 'cuda:1'}
    """
    if device is None or torch.device(device).type == "cpu":
        return {}
    device = torch.device(device)
    return {"env_device": torch.device("cpu"), "policy_device": device, "storing_device": device}


def make_collector(
    env_fn: Callable[[], EnvBase],
    policy: Any,
    frames_per_batch: int,
    num_workers: int,
    seed: int,
    *,
    direct_policy: bool = True,
    device: torch.device | str | None = None,
    collection: str = "sync",
    backend: str = "local",
    ray_address: str | None = None,
    learner_threads: int | None = None,
):
    """A TorchRL collector: in-process for one worker, ``MultiSyncCollector`` for several.

    ``env_fn`` may build a batched env (``batch_size=[n]``, e.g. ``make_goal_env(...,
    num_envs=n)``): the policy is then called once per step for its ``n`` envs, and with
    ``frames_per_batch`` a multiple of ``n * T`` each batch holds whole episodes (all envs of a
    goal task truncate together at ``T``). ``direct_policy`` calls the policy's plain
    TensorDictModules without TensorDict dispatch (:class:`_DirectPolicy`, the same
    computation and draws). ``device`` is the policy's device (the learner's): with a GPU,
    the envs stay on the cpu and the collector moves each step's observations to the policy
    and its actions back, storing the steps on ``device`` (:func:`collector_devices`).

    ``collection="overlap"`` (see :mod:`torchrl_hcg.trainers.overlap`) always runs the envs in
    worker processes (a ``MultiSyncCollector``, also for one worker) on a copy of ``policy``:
    the workers see new weights only when they are sent
    (``collector.update_policy_weights_(policy)``), never while the learner changes its own.
    ``backend="ray"`` gives TorchRL's :class:`~torchrl.collectors.distributed.RayCollector` of
    ``num_workers`` remote :class:`~torchrl.collectors.Collector` s (one CPU each), on the Ray
    cluster at ``ray_address`` or a local Ray instance (:func:`~torchrl_hcg.trainers.overlap.ray_init_config`);
    each actor holds its own copy of the policy, sent new weights the same way. To keep the
    learner's module the weights are sent from, wrap ``policy`` first
    (``_DirectPolicy(policy)``, ``direct_policy=False``), as :func:`build_trainer` does.

    ``learner_threads`` is the torch thread count this process keeps beside synchronous
    worker processes. Left ``None``, TorchRL's ``MultiSyncCollector`` lowers it to
    ``max(1, threads - workers)``, which suits workers that run *while* the learner trains
    (``collection="overlap"``); in the synchronous loop the workers wait while the learner
    trains, so :func:`build_trainer` passes ``cfg.threads`` and the learner keeps its cores.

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
    devices = collector_devices(device)
    if backend == "ray":
        return _make_ray_collector(env_fn, policy, frames_per_batch, num_workers, seed, ray_address)
    if backend != "local":
        raise ValueError(f"backend={backend!r} is unknown; expected 'local' or 'ray'.")
    if collection == "overlap":
        # the workers' own copy of the weights (the learner changes its own during collection)
        collector = MultiSyncCollector(
            [env_fn] * num_workers, copy.deepcopy(policy), frames_per_batch=frames_per_batch, total_frames=-1,
            cat_results="stack", auto_register_policy_transforms=False, **devices,
        )
    elif num_workers == 1:
        collector = Collector(
            env_fn, policy, frames_per_batch=frames_per_batch, total_frames=-1, auto_register_policy_transforms=False,
            **devices,
        )
    else:
        collector = MultiSyncCollector(
            [env_fn] * num_workers, policy, frames_per_batch=frames_per_batch, total_frames=-1, cat_results="stack",
            auto_register_policy_transforms=False, num_threads=learner_threads, **devices,
        )
    collector.set_seed(seed)
    return collector


def _make_ray_collector(
    env_fn: Callable[[], EnvBase], policy: Any, frames_per_batch: int, num_workers: int, seed: int,
    ray_address: str | None,
):
    """TorchRL's RayCollector of ``num_workers`` remote ``Collector`` s, gathering
    ``frames_per_batch / num_workers`` steps each per batch and stacked (``sync=True``)."""
    from torchrl.collectors import Collector
    from torchrl.collectors.distributed import RayCollector

    if frames_per_batch % num_workers:
        raise ValueError(f"{frames_per_batch} frames per batch do not split over {num_workers} Ray collectors.")
    init = ray_init_config(ray_address, num_workers)
    logger.info("Ray collectors: %d remote collectors, ray.init(%s)", num_workers, init)
    collector = RayCollector(
        [env_fn] * num_workers, policy, frames_per_batch=frames_per_batch, total_frames=ENDLESS_FRAMES,
        collector_class=Collector, sync=True, ray_init_config=init,
        remote_configs={"num_cpus": 1, "num_gpus": 0},
        collector_kwargs={"auto_register_policy_transforms": False},
    )
    collector.set_seed(seed)  # one seed after the other, as MultiSyncCollector's workers
    collector.map_fn("reset")  # the envs were reset when built, all with the same seed: again under their own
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

    ``cfg.device`` is the learner's device (:func:`~torchrl_hcg.trainers.config.resolve_device`):
    the networks and the normaliser, the replay storage (and so the relabelling and the
    rewards, computed on sampled batches), the loss, the HCG curriculum and the neighbour
    queries' results live there; the envs (MuJoCo) run on the cpu, the collector moves
    observations to the policy and actions back, and the evaluation rollouts move each step
    to the policy's device. Random draws use cpu generators on every device.

    Examples:
        >>> cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"size": 2000},
        ...        "model": {"hidden": [32, 32]},
        ...        "trainer": {"epochs": 1, "cycles_per_epoch": 1, "updates_per_cycle": 2,
        ...                    "batch_size": 16, "test_episodes": 1}}
        >>> trainer = build_trainer(cfg)
        >>> trainer.train()[-1]["env_steps"]
        50
    """
    cfg = validate_config(cfg)
    seed = int(cfg.seed)
    seed_everything(seed)
    device = resolve_device(cfg.device)
    logger.info("learner on %s (device=%s); envs on the cpu", device, cfg.device)
    name = cfg.env.name
    env_kwargs = dict(cfg.env.kwargs or {})
    T = int(env_kwargs.get("max_episode_steps") or env_horizon(name))
    env_fn = _env_factory(name, seed, ENV_DEVICE, env_kwargs)
    probe = env_fn()
    spec = probe.observation_spec
    obs_dim = spec["observation"].shape[-1]
    goal_dim = spec["desired_goal"].shape[-1]
    action_spec = probe.action_spec
    action_dim = action_spec.shape[-1]
    max_action = float(action_spec.space.high.max())
    probe.close()

    gamma = cfg.optim.gamma or 1.0 - 1.0 / T
    actor, critic, normalizer = make_goal_actor_critic(
        obs_dim,
        goal_dim,
        action_dim,
        hidden=tuple(cfg.model.hidden),
        max_action=max_action,
        goal_input=cfg.model.goal_input,
        norm_eps=cfg.model.norm_eps,
        norm_clip=cfg.model.norm_clip,
        clip_obs=cfg.model.clip_obs,
        layer_norm=bool(cfg.model.layer_norm),
    )
    actor.to(device)  # the critic shares the normaliser; the loss copies the parameters where they are
    critic.to(device)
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
        "device": device,
    }
    parts = REPLAY_KINDS[cfg.replay.kind](cfg, ctx)
    precision = str(cfg.optim.precision)
    matmul_dtype = resolve_precision(precision, device)
    parts["loss"].set_precision(matmul_dtype)
    compile_update = bool(cfg.optim.compile)
    fused = cfg.optim.fused
    # auto: fused Adam wherever the update is not the exact fp32 recipe anyway (bf16 or compiled)
    fused = (matmul_dtype is torch.bfloat16 or compile_update) if fused == "auto" else bool(fused)
    logger.info("update: matmuls in %s (optim.precision=%s), fused Adam %s, compile %s",
                matmul_dtype, precision, fused, compile_update)
    generator = torch.Generator().manual_seed(seed)
    size = int(cfg.replay.size)
    rb = make_episode_buffer(
        capacity=size,
        horizon=T,
        sampler=parts["sampler"],
        transform=parts["transform"],
        batch_size=int(cfg.trainer.batch_size),
        storage=cfg.replay.storage,
        scratch_dir=(
            str(Path(run_dir) / "replay_memmap")
            if run_dir is not None and cfg.replay.storage == "memmap"
            else None
        ),
        generator=generator,
        device=device,
    )
    exploration = GaussianEpsilonExploration(
        noise_eps=cfg.explore.noise_eps,
        random_eps=cfg.explore.random_eps,
        max_action=max_action,
    )
    # the first cycle's flag before any worker copies the policy (the trainer keeps it up to date)
    exploration.random_only = int(cfg.explore.initial_random_steps) > 0
    behaviour = TensorDictSequential(actor, exploration)
    loop = LoopConfig(
        epochs=int(cfg.trainer.epochs),
        cycles_per_epoch=int(cfg.trainer.cycles_per_epoch),
        episodes_per_cycle=int(cfg.trainer.episodes_per_cycle),
        updates_per_cycle=int(cfg.trainer.updates_per_cycle),
        batch_size=int(cfg.trainer.batch_size),
        test_episodes=int(cfg.trainer.test_episodes),
        checkpoint_every=int(cfg.trainer.checkpoint_every),
        initial_random_steps=int(cfg.explore.initial_random_steps),
        target_update_every=None if cfg.optim.target_update_every is None else int(cfg.optim.target_update_every),
    )
    workers = int(cfg.env.num_workers)
    per_worker = int(cfg.env.envs_per_worker)
    # envs_per_worker > 1: one batched env per worker (one policy call per step for all)
    collector_env_fn = env_fn if per_worker == 1 else _env_factory(name, seed, ENV_DEVICE, env_kwargs, per_worker)
    collection, backend = str(cfg.env.collection), str(cfg.env.backend)
    collector_policy = _DirectPolicy(behaviour)  # the learner's: what the collector's copy is sent from
    collector = make_collector(
        collector_env_fn, collector_policy, loop.episodes_per_cycle * T, workers, seed, device=device,
        direct_policy=False, collection=collection, backend=backend, ray_address=cfg.env.ray_address,
        learner_threads=int(cfg.threads) if collection == "sync" else None,  # the workers wait while it trains
    )
    own_copy = collection == "overlap" or backend == "ray"  # the collector's policy is a copy: weights are sent
    logger.info("collection=%s on %s collectors (%d workers)", collection, backend, workers)
    eval_env = make_eval_env(name, seed, ENV_DEVICE, env_kwargs, int(cfg.trainer.eval_envs),
                             cfg.trainer.eval_seed)
    return GoalDDPGTrainer(
        collector=collector,
        replay_buffer=rb,
        loss=parts["loss"],
        normalizer=normalizer,
        eval_env=eval_env,
        policy=actor,
        horizon=T,
        config=loop,
        polyak=float(cfg.optim.polyak),
        actor_lr=float(cfg.optim.actor_lr),
        critic_lr=float(cfg.optim.critic_lr),
        run_logger=run_logger,
        run_dir=run_dir,
        on_cycle=on_cycle,
        on_epoch=on_epoch,
        hooks=parts.get("hooks", []),
        seed=seed,
        eval_seed=cfg.trainer.eval_seed,
        fused=fused,
        sample_block=bool(cfg.optim.sample_block),
        compile=compile_update,
        device=device,
        collection=collection,
        collector_policy=collector_policy if own_copy else None,
        exploration=exploration,
    )


def make_eval_env(
    name: str, seed: int, device: str, kwargs: Mapping | None = None, num_envs: int = 1, eval_seed: int | None = None
) -> EnvBase:
    """The evaluation env: one env seeded ``seed + EVAL_SEED_OFFSET`` (its generator runs on
    across evaluations), or with ``eval_seed`` set, envs seeded from ``eval_seed`` alone, so
    every method and seed is evaluated on the same episodes. ``num_envs > 1`` batches them in
    one env of ``batch_size [num_envs]`` (``make_goal_env(num_envs=...)``: one policy call per
    step for all). ``device`` is the env's (outputs) device; :func:`build_trainer` runs it on the
    cpu and moves each step to the policy's device."""
    base = seed + EVAL_SEED_OFFSET if eval_seed is None else int(eval_seed)
    return _env_factory(name, base, device, kwargs, None if num_envs == 1 else num_envs)()


def _ddpg_loss(cfg: Any, ctx: dict, cls: type = GoalDDPGLoss, index: Any = None, **kwargs) -> GoalDDPGLoss:
    nets = (ctx["actor"], ctx["critic"]) if index is None else (ctx["actor"], ctx["critic"], index)
    return cls(
        *nets,
        gamma=ctx["gamma"],
        action_l2=float(cfg.optim.action_l2),
        max_action=ctx["max_action"],
        clip_return=bool(cfg.optim.clip_return),
        **kwargs,
    )


@register_replay_kind("her")
def _her(cfg: Any, ctx: dict) -> dict:
    sampler = HERSampler(
        strategy=cfg.replay.strategy,
        replay_k=float(cfg.replay.replay_k),
        actual_fraction=float(cfg.replay.actual_fraction),
        actual_warm_up=int(cfg.replay.actual_warm_up),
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


def tied_eps2(lipschitz: float, radius: float) -> float:
    """ε2 of Eq. 6 tied to Eq. 5 (``hcg.eps2=null``, the default): ``1 / (L·ε1)``
    (:func:`torchrl_hcg.objectives.bounds.tied_eps2`), refusing ``L·ε1 = 0`` with the config
    fields named.

    Raises:
        ValueError: for ``L·ε1 = 0`` (no finite ε2; give ``hcg.eps2``).

    Examples:
        >>> tied_eps2(5.0, 1.0)
        0.2
    """
    try:
        return bounds.tied_eps2(lipschitz, radius)
    except ValueError:
        raise ValueError(
            f"Config field hcg.eps2=null ties eps2 to 1/(L*eps1), undefined for hcg.lipschitz={lipschitz} and "
            f"hcg.radius={radius}; set hcg.eps2 to a number."
        ) from None


@register_replay_kind("hcg")
def _hcg(cfg: Any, ctx: dict) -> dict:
    """HCG: the neighbour index, the curriculum sampler and the lower-bound target, each
    switchable (``hcg.curriculum``, ``hcg.lower_bound``, ``hcg.relative_goals``)."""
    h = cfg.hcg
    seed = ctx["seed"]
    state_weight = h.state_weight
    if state_weight == "balanced":
        state_weight = balanced_state_weight(ctx["obs_dim"], ctx["goal_dim"])
        logger.info("hcg.state_weight=balanced: l = sqrt(%d/%d) = %.3f", ctx["goal_dim"], ctx["obs_dim"], state_weight)
    nn_index = NeighbourIndex(
        seed=seed,
        state_weight=float(state_weight),
        num_clusters=h.num_clusters,
        num_neighbours=h.num_neighbours,
        radius=float(h.radius),
        candidate_factor=h.candidate_factor,
        flat_max_size=h.flat_max_size,
        ivf_nlist=h.ivf_nlist,
        ivf_nprobe=h.ivf_nprobe,
        recall_target=None if h.ivf_recall_target is None else float(h.ivf_recall_target),
    )
    # hcg.max_index_points: an int, or null / "all" = the whole buffer
    max_points = None if h.max_index_points in (None, "all") else int(h.max_index_points)
    index = ReplayNeighbourIndex(
        ctx["normalizer"],
        nn_index,
        max_points=max_points,
        hindsight_fraction=float(h.hindsight_fraction),
        goal_space="relative" if h.relative_goals else "absolute",
        generator=torch.Generator().manual_seed(seed + 1),
    )
    replay_k = float(cfg.replay.replay_k)
    if h.curriculum:
        sampler = HCGSampler(
            index,
            replay_k=replay_k,
            num_candidates=h.num_candidates,
            candidate_pool=h.candidate_pool,
            pool_candidates=h.pool_candidates,
            weighting=h.weighting,
            density_impl=h.density_impl,
            density_chunk=h.density_chunk,
            actual_fraction=float(cfg.replay.actual_fraction),
            actual_warm_up=int(cfg.replay.actual_warm_up),
            curriculum=ClusterSkewedGMM(alpha=float(h.alpha), device=ctx["device"]),
        )
    else:
        sampler = HERSampler("future", replay_k=replay_k, actual_fraction=float(cfg.replay.actual_fraction),
                             actual_warm_up=int(cfg.replay.actual_warm_up))
    eps2 = tied_eps2(h.lipschitz, h.radius) if h.eps2 is None else float(h.eps2)
    if h.eps2 is None:
        logger.info("hcg.eps2=null: eps2 = 1/(L*eps1) = 1/(%g*%g) = %g (tied to Eq. 5)", h.lipschitz, h.radius, eps2)
    dtype = resolve_neighbour_dtype(h.neighbour_dtype, ctx["device"])
    logger.info("HCG neighbours' forward passes in %s (hcg.neighbour_dtype=%s)", dtype, h.neighbour_dtype)
    loss = _ddpg_loss(
        cfg,
        ctx,
        cls=HCGDDPGLoss,
        index=index,
        lipschitz=float(h.lipschitz),
        eps2=eps2,
        bound_mode=h.bound_mode,
        familiarity=h.familiarity,
        min_neighbours=h.min_neighbours,
        use_bound=h.lower_bound,
        bound_values=h.bound_values,
        diagnose_every=h.diagnose_every,
        neighbour_dtype=dtype,
    )
    hook = HCGHook(
        index,
        sampler if isinstance(sampler, HCGSampler) else None,
        loss,
        rebuild_every=h.rebuild_every,
        curriculum_every=h.curriculum_every,
        validity_points=h.validity_points,
        p_ve_points=h.p_ve_points,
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


def _constant_energy(trajectories: torch.Tensor) -> torch.Tensor:
    return torch.ones(trajectories.shape[0], dtype=torch.float64)


@register_replay_kind("ebp")
def _ebp(cfg: Any, ctx: dict) -> dict:
    """HER with Energy-Based Prioritization (Zhao & Tresp, 2018): episodes drawn by
    trajectory energy, then HER future relabelling."""
    from torchrl_hcg.data.ebp import EBPSampler

    name = cfg.env.name
    # FetchReach's achieved goal is the gripper, not an object: EBP defines no energy there
    family = "fetch_reach" if str(name).startswith("FetchReach") else task_family(name)
    energy = cfg.ebp.energy
    try:
        sampler = EBPSampler(
            family,
            energy_fn=_constant_energy if energy == "constant" else None,
            clip_energy=cfg.ebp.clip_energy,
            temperature=float(cfg.ebp.temperature),
            replay_k=float(cfg.replay.replay_k),
            energy_kwargs={"include_first": bool(cfg.ebp.include_first)},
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
        replay_k=float(cfg.replay.replay_k),
        num_candidates=int(cfg.cher.num_candidates),
        num_selected=int(cfg.cher.num_selected),
        num_neighbours=int(cfg.cher.num_neighbours),
        lambda_growth=float(cfg.cher.lambda_growth),
        lambda_reset_every=(
            int(cfg.trainer.cycles_per_epoch) * int(cfg.trainer.updates_per_cycle)
            if cfg.cher.lambda_reset == "epoch" else None
        ),
        stochastic=bool(cfg.cher.stochastic),
        subset_size=cfg.cher.subset_size,
        symmetric=bool(cfg.cher.symmetric),
        self_similarity=bool(cfg.cher.self_similarity),
        grouped=bool(cfg.cher.grouped),
        # optim.sample_block draws a cycle's batches in one call: each batch stays one step
        step_batch_size=int(cfg.trainer.batch_size),
    )
    return _her_parts(cfg, ctx, sampler)
