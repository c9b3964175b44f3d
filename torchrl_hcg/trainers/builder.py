"""Builds a trainer from a (hydra/OmegaConf or plain dict) config: envs, models, buffer, loss."""
from __future__ import annotations

import logging
import random
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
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
from torchrl_hcg.objectives.bounds import BOUND_MODES
from torchrl_hcg.objectives.ddpg import GoalDDPGLoss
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
    for field, allowed in (
        ("hcg.bound_mode", BOUND_MODES),
        ("hcg.neighbour_dtype", NEIGHBOUR_DTYPES),
        ("hcg.p_ve_points", P_VE_POINTS),
    ):
        value = _get(cfg, field, allowed[0])
        if value not in allowed:
            raise ValueError(f"Config field {field}={value!r} is unknown; expected one of {list(allowed)}.")
    workers = int(_get(cfg, "env.num_workers", 1))
    per_cycle = int(_get(cfg, "trainer.episodes_per_cycle", 2))
    if per_cycle % workers:
        raise ValueError(
            f"Config field trainer.episodes_per_cycle={per_cycle} must be a multiple of env.num_workers={workers}."
        )


EVAL_SEED_OFFSET = 10_000  # the evaluation env of a run with seed s is seeded s + 10_000


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _env_factory(name: str, seed: int, device: str, kwargs: Mapping | None = None) -> Callable[[], EnvBase]:
    kwargs = dict(kwargs or {})

    def make() -> EnvBase:
        return make_goal_env(name, seed=seed, device=device, **kwargs)

    return make


def make_collector(env_fn: Callable[[], EnvBase], policy: Any, frames_per_batch: int, num_workers: int, seed: int):
    """A TorchRL collector: in-process for one worker, ``MultiSyncCollector`` for several."""
    from torchrl.collectors import Collector, MultiSyncCollector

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
    collector = make_collector(env_fn, behaviour, loop.episodes_per_cycle * T, workers, seed)
    eval_env = _env_factory(name, seed + EVAL_SEED_OFFSET, device, env_kwargs)()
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
    )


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
    nn_index = NeighbourIndex(
        seed=seed, **{k: cast(h(k, None)) for k, cast in index_keys.items() if h(k, None) is not None}
    )
    index = ReplayNeighbourIndex(
        ctx["normalizer"],
        nn_index,
        max_points=int(h("max_index_points", 100_000)),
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
        stochastic=bool(_get(cfg, "cher.stochastic", True)),
        subset_size=_get(cfg, "cher.subset_size", None),
        symmetric=bool(_get(cfg, "cher.symmetric", True)),
        self_similarity=bool(_get(cfg, "cher.self_similarity", True)),
        grouped=bool(_get(cfg, "cher.grouped", True)),
    )
    return _her_parts(cfg, ctx, sampler)
