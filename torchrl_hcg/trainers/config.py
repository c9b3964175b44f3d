"""The recipe's config schema: hydra structured configs, the single source of defaults and types.

Every field of ``recipes/ddpg_hcg.py`` is declared here once, with its type, its default and
what it allows (a list of choices or a range, in the field's metadata). Hydra composes the
recipe from this schema (registered in the ConfigStore as ``ddpg_hcg_schema`` when this
module is imported), so a misspelt key, a value of the wrong type or one outside what is allowed fails before anything
runs; ``recipes/config/ddpg_hcg.yaml`` keeps only the presets (``scale=``) and hydra's own
settings. :func:`merge_config` gives any plain dict or OmegaConf config the same defaults
and checks, which is how :func:`~torchrl_hcg.trainers.build_trainer` reads a config.

Every default equals the baselines HER value (one worker) unless its comment says otherwise;
``docs/method.md`` gives the sources.

Examples:
    >>> cfg = merge_config({"env": {"name": "FetchPush-v4"}, "trainer": {"batch_size": "512"}})
    >>> cfg.trainer.batch_size, cfg.replay.kind, cfg.hcg.lipschitz
    (512, 'hcg', 5.0)
    >>> try:
    ...     merge_config({"hcg": {"familiarity": "strict"}})
    ... except ValueError as err:
    ...     print(err)
    Config field hcg.familiarity='strict' is unknown; expected one of ['threshold', 'lipschitz'].
"""
from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_hcg.data.curriculum import COMPONENT_LOG_PROB_IMPLS
from torchrl_hcg.data.hcg_sampler import CANDIDATE_POOLS, SIR_WEIGHTINGS
from torchrl_hcg.data.hcg_updater import P_VE_POINTS
from torchrl_hcg.data.her import STRATEGIES
from torchrl_hcg.modules import GOAL_INPUTS
from torchrl_hcg.objectives.bounds import BOUND_MODES, FAMILIARITY_RULES
from torchrl_hcg.objectives.ddpg import PRECISIONS
from torchrl_hcg.objectives.hcg import NEIGHBOUR_DTYPES
from torchrl_hcg.objectives.value import BOUND_VALUES
from torchrl_hcg.trainers.overlap import COLLECTIONS, COLLECTOR_BACKENDS
from torchrl_hcg.utils.run_logger import BACKENDS, WANDB_MODES

__all__ = [
    "CHER_LAMBDA_RESETS",
    "DEVICES",
    "CherConfig",
    "EBP_ENERGIES",
    "EbpConfig",
    "EnvConfig",
    "ExploreConfig",
    "HCGConfig",
    "LoggerConfig",
    "ModelConfig",
    "OptimConfig",
    "RecipeConfig",
    "ReplayConfig",
    "SCHEMA_NAME",
    "TrainerConfig",
    "check_device",
    "check_fields",
    "merge_config",
    "register_configs",
    "resolve_device",
]

#: ``cher.lambda_reset``: λ's learning step runs on all training (``never``) or restarts every
#: epoch (``epoch``, as the CHER code does)
CHER_LAMBDA_RESETS = ("never", "epoch")
#: ``ebp.energy``: the trajectory energy of EBP, or one equal energy for every episode (the
#: degenerate setting that must reproduce HER batch for batch, ``tests/test_equivalence.py``)
EBP_ENERGIES = ("trajectory", "constant")
#: ``device``: the learner's device (networks, normaliser, replay storage, relabelling, rewards,
#: loss, curriculum, neighbour-query results); ``auto`` is ``cuda`` when CUDA is available, else
#: ``cpu``; ``cuda:N`` names one GPU. The envs always run on the CPU (MuJoCo).
DEVICES = ("cpu", "auto", "cuda", "cuda:N")
_CUDA_N = re.compile(r"cuda:(\d+)")
#: the name of the schema in hydra's ConfigStore (the first entry of the recipe's defaults list)
SCHEMA_NAME = "ddpg_hcg_schema"


def _f(default: Any = dataclasses.MISSING, *, factory: Any = None, choices: tuple | None = None,
       ge: float | None = None, gt: float | None = None, le: float | None = None, lt: float | None = None,
       words: tuple[str, ...] = (), each: bool = False) -> Any:
    """A field with its allowed values in the metadata: ``choices``, or a range (``ge``,
    ``gt``, ``le``, ``lt``) for numbers, with ``words`` the strings a number field also takes
    (``"balanced"``, ``"all"``); ``each`` applies the check to every item of a list."""
    meta = {k: v for k, v in dict(choices=choices, ge=ge, gt=gt, le=le, lt=lt).items() if v is not None}
    if words:
        meta["words"] = words
    if each:
        meta["each"] = True
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class EnvConfig:
    """The task and how it is collected (``env.*``): a gymnasium-robotics goal task or
    ``PointMassGoal-v0``, env worker processes (more than one: a ``MultiSyncCollector``), envs
    per worker, ``collection`` (``sync``, or ``overlap``: the next cycle collected while the
    learner trains) and the collectors' backend.

    Example:
        >>> cfg = merge_config({"env": {"name": "FetchPush-v4", "num_workers": 2}})
        >>> cfg.env.name, cfg.env.num_workers, cfg.env.collection
        ('FetchPush-v4', 2, 'sync')
        >>> try:
        ...     merge_config({"env": {"num_workers": 0}})
        ... except ValueError as err:
        ...     print(err)
        Config field env.num_workers=0 is not allowed; expected a number >= 1.
    """

    name: str = "FetchReach-v4"  # a gymnasium-robotics goal task or PointMassGoal-v0
    num_workers: int = _f(1, ge=1)  # env worker processes; > 1 uses MultiSyncCollector
    # envs stepped together in each worker, one policy call per step for all (a batched GoalGymEnv);
    # episodes_per_cycle % (num_workers * envs_per_worker) == 0; > 1 seeds the envs differently
    # (other episodes than 1); see benchmarks/README.md (a)
    envs_per_worker: int = _f(1, ge=1)
    kwargs: dict[str, Any] = _f(factory=dict)  # passed to make_goal_env (gym.make kwargs, or PointMassGoalEnv options)
    # sync: collect a cycle's episodes, then train on them (exact, the default) | overlap: collect the next
    # cycle's episodes in the collector's processes while the learner trains on this one's (network weights
    # one cycle behind; a resume loses and duplicates nothing but is not promised bit-exact); overlap.py, README.md
    collection: str = _f("sync", choices=COLLECTIONS)
    # local: env workers on this machine | ray: TorchRL's RayCollector, env.num_workers Ray actors (needs the
    # distributed extra, device=cpu)
    backend: str = _f("local", choices=COLLECTOR_BACKENDS)
    # env.backend=ray: the cluster to join (auto, host:6379 or ray://host:10001); null: a local Ray instance
    ray_address: str | None = None


@dataclass
class ReplayConfig:
    """The replay buffer and its relabelling (``replay.*``): the sampler ``kind`` (``hcg``,
    ``her``, ``ebp``, ``cher`` or a registered one), HER's strategy and ``replay_k`` (relabel
    probability ``1 - 1/(1 + k)``), mrl's share of stored desired goals, size and storage.

    Example:
        >>> cfg = merge_config({"replay": {"kind": "her", "replay_k": 1}})
        >>> cfg.replay.kind, cfg.replay.replay_k, cfg.replay.size
        ('her', 1.0, 1000000)
        >>> try:
        ...     merge_config({"replay": {"storage": "disk"}})
        ... except ValueError as err:
        ...     print(err)
        Config field replay.storage='disk' is unknown; expected one of ['tensor', 'memmap'].
    """

    kind: str = "hcg"  # hcg | her | ebp | cher, or a kind added with register_replay_kind (everything else equal)
    strategy: str = _f("future", choices=STRATEGIES)
    replay_k: float = _f(4.0, ge=0)  # relabel probability 1 - 1/(1+k) = 0.8; 1: the paper's 1:1
    # share of the hindsight goals that are stored desired goals of random transitions instead ("actual"
    # goals, mrl's futureactual: replay_k 4 with 0.5 is its futureactual_2_2); replay.kind=her, or hcg
    # with hcg.candidate_pool=future (after the curriculum's draw)
    actual_fraction: float = _f(0.0, ge=0, le=1)
    # no actual goals while the buffer holds fewer transitions than this (mrl's future_warm_up, 25k)
    actual_warm_up: int = _f(0, ge=0)
    size: int = _f(1_000_000, ge=1)  # transitions (rounded down to whole episodes)
    storage: str = _f("tensor", choices=("tensor", "memmap"))  # tensor (RAM) | memmap (files in the run folder)


@dataclass
class ModelConfig:
    """The actor's and critic's networks and the input normaliser (``model.*``): hidden
    widths, goal inputs (absolute, relative or both), the normaliser's ``eps`` and clip, LayerNorm.

    Example:
        >>> merge_config({}).model.hidden
        [256, 256, 256]
        >>> try:
        ...     merge_config({"model": {"hidden": [256, 0]}})
        ... except ValueError as err:
        ...     print(err)
        Config field model.hidden=[256, 0] is not allowed; expected a list of items each a number >= 1.
    """

    hidden: list[int] = _f(factory=lambda: [256, 256, 256], ge=1, each=True)
    goal_input: str = _f("absolute", choices=GOAL_INPUTS)
    norm_eps: float = _f(0.01, gt=0)
    norm_clip: float = _f(5.0, gt=0)
    clip_obs: float = _f(200.0, gt=0)
    layer_norm: bool = False  # LayerNorm after each hidden layer's Linear, before its ReLU (mrl's Fetch networks)


@dataclass
class OptimConfig:
    """The update (``optim.*``): learning rates, polyak, γ (``null``: ``1 - 1/T``), target
    clipping, matmul precision (``fp32``, ``bf16``, ``auto`` by CPU), fused Adam, compile and
    block sampling.

    Example:
        >>> cfg = merge_config({"optim": {"precision": "bf16"}})
        >>> cfg.optim.precision, cfg.optim.polyak, cfg.optim.gamma
        ('bf16', 0.95, None)
        >>> try:
        ...     merge_config({"optim": {"polyak": 1.0}})
        ... except ValueError as err:
        ...     print(err)
        Config field optim.polyak=1.0 is not allowed; expected a number >= 0 and < 1.
    """

    actor_lr: float = _f(0.001, gt=0)
    critic_lr: float = _f(0.001, gt=0)
    polyak: float = _f(0.95, ge=0, lt=1)
    gamma: float | None = _f(None, gt=0, lt=1)  # null: 1 - 1/T (0.98 for Fetch, 0.99 for Hand)
    action_l2: float = _f(1.0, ge=0)
    clip_return: bool = True  # clip targets to [-1/(1-gamma), 0]
    # speed of the update (benchmarks/README.md); the defaults are the exact fp32 recipe
    # fp32 | bf16 (autocast matmuls, fp32 weights/targets/losses) | auto: bf16 on AMX/AVX-512-BF16 CPUs
    precision: str = _f("fp32", choices=PRECISIONS)
    # fused Adam; auto = on when precision is bf16 or compile is true
    fused: bool | str = _f("auto", choices=("auto", True, False))
    compile: bool = False  # torch.compile the networks' calls and the Adam steps (measured slower on CPU)
    sample_block: bool = False  # draw a cycle's updates_per_cycle batches in one sample call (other draw order)
    # one polyak step every this many gradient steps (mrl's target_network_update_freq); null: one per cycle
    target_update_every: int | None = _f(None, ge=1)


@dataclass
class ExploreConfig:
    """Exploration of the training episodes (``explore.*``): Gaussian action noise and the
    probability of a uniformly random action (baselines' ``noise_eps`` and ``random_eps``),
    and an initial phase of uniformly random actions (mrl's ``initial_explore``; whole
    cycles, while fewer than ``initial_random_steps`` env steps were collected).

    Example:
        >>> cfg = merge_config({})
        >>> cfg.explore.noise_eps, cfg.explore.random_eps
        (0.2, 0.3)
        >>> try:
        ...     merge_config({"explore": {"random_eps": 1.5}})
        ... except ValueError as err:
        ...     print(err)
        Config field explore.random_eps=1.5 is not allowed; expected a number >= 0 and <= 1.
    """

    noise_eps: float = _f(0.2, ge=0)
    random_eps: float = _f(0.3, ge=0, le=1)
    # collect with uniformly random actions while fewer env steps than this are stored (mrl's initial_explore)
    initial_random_steps: int = _f(0, ge=0)


@dataclass
class HCGConfig:
    """HCG (``replay.kind=hcg``); every choice is explained in ``docs/method.md``.

    Example:
        >>> cfg = merge_config({"hcg": {"bound_mode": "max", "min_neighbours": 3}})
        >>> cfg.hcg.bound_mode, cfg.hcg.min_neighbours, cfg.hcg.eps2, cfg.hcg.num_clusters
        ('max', 3, None, 64)
        >>> try:
        ...     merge_config({"hcg": {"max_index_points": "some"}})
        ... except ValueError as err:
        ...     print(err)
        Config field hcg.max_index_points='some' is not allowed; expected a number >= 1 or 'all'.
    """

    curriculum: bool = True  # ablation switch: false = HER future goals (no GMM curriculum)
    lower_bound: bool = True  # ablation switch: false = the usual DDPG target (F still logged)
    relative_goals: bool = True  # ablation switch: false = index/curriculum on g instead of g~ = g - g_s
    num_clusters: int = _f(64, ge=1)  # K, k-means clusters (Sec. 3.2)
    # l of Eq. 3 (on normalised features); balanced: sqrt(goal_dim/obs_dim), both terms alike
    state_weight: float | str = _f(1.0, ge=0, words=("balanced",))
    num_neighbours: int = _f(8, ge=1)  # n
    radius: float = _f(1.0, gt=0)  # eps1, neighbourhood radius of Eq. 3 (normalised units)
    lipschitz: float = _f(5.0, ge=0)  # L of Eqs. 5-6
    # likelihood threshold of Eq. 6 (F <= eps2: use the bound); null: 1 / (L eps1), tied to Eq. 5 (a state
    # is unfamiliar only when a neighbour's value differs by more than L eps1, which Eq. 5 allows for no
    # neighbour inside the radius: the calibrated default, chosen by the sweep of docs/lab-notes.md 5);
    # 1.0 was the default before (the committed runs of 13-17 Dec)
    eps2: float | None = _f(None, ge=0)
    # replace: Eq. 6 as written | max: the bound may only raise the value
    bound_mode: str = _f("replace", choices=BOUND_MODES)
    # unfamiliar if: threshold: F <= eps2 (Eq. 6 as written) | lipschitz: |Q - Q_i| > L d_i for a
    # neighbour (Eq. 5 broken)
    familiarity: str = _f("threshold", choices=FAMILIARITY_RULES)
    # the bound applies (and p_ve counts a point) only with at least this many neighbours
    min_neighbours: int = _f(1, ge=1)
    # where Eq. 6's bound is computed: unfamiliar: only for the next states it can act on (Q'(s_i, a_i) of their
    # neighbours alone; the same targets, about half the neighbours' critic rows) | all: every next state with
    # neighbours (it also logs train/hcg/bound_gap over all of them, as the runs up to tag paper-25 did)
    bound_values: str = _f("unfamiliar", choices=BOUND_VALUES)
    # with lower_bound=false: compute (and log) F and the other Eq. 6 terms on every k-th gradient step only,
    # the same targets at about a HER step's cost (1: every step, as every run up to tag mrl-29 did);
    # must be 1 with the bound
    diagnose_every: int = _f(1, ge=1)
    alpha: float = _f(-0.5, ge=-1, le=0)  # skew exponent of p_he
    rebuild_every: int = _f(50, ge=1)  # episodes between index / k-means rebuilds
    curriculum_every: int = _f(10, ge=1)  # cycles between curriculum (GMM) updates
    validity_points: int = _f(4096, ge=1)  # indexed experiences whose F is evaluated per curriculum update
    # indexed points per rebuild; null (or all): the whole buffer, IVF above flat_max_size
    max_index_points: int | str | None = _f(100_000, ge=1, words=("all",))
    hindsight_fraction: float = _f(0.5, ge=0, le=1)  # share of indexed points under build-time hindsight goals
    # all: p_ve counts every valid indexed point (paper) | hindsight: hindsight-goal points only
    p_ve_points: str = _f("all", choices=P_VE_POINTS)
    num_candidates: int = _f(8, ge=1)  # SIR candidates per relabelled transition
    # future: SIR over the episode's future goals, relabelled rows only | pool: every row, original + future +
    # stored goals (the pool p_ve counts)
    candidate_pool: str = _f("future", choices=CANDIDATE_POOLS)
    pool_candidates: int = _f(8, ge=0)  # candidate_pool=pool: goals of uniformly drawn stored transitions per row
    # SIR weights: ratio (toward p_i, Sec. 3.3) | density (proportional to p_i) | flat (none: the pool's own
    # make-up, the control that separates it from the curriculum's weighting)
    weighting: str = _f("ratio", choices=SIR_WEIGHTINGS)
    # SIR weights' Gaussian densities: quadratic (one float64 product, fast) | cholesky32 (the float32
    # computation before 17 Dec 2026, which reproduces earlier runs' draws bit for bit)
    density_impl: str = _f("quadratic", choices=COMPONENT_LOG_PROB_IMPLS)
    # SIR candidates whose densities are evaluated at a time (bounds the temporaries; same weights at any value)
    density_chunk: int = _f(16384, ge=1)
    # auto: bfloat16 on a CPU with native bf16, else float32
    neighbour_dtype: str = _f("auto", choices=NEIGHBOUR_DTYPES)
    candidate_factor: int = _f(4, ge=1)  # FAISS candidates per neighbour, reranked by Eq. 3
    flat_max_size: int = _f(4096, ge=1)  # flat FAISS index up to this many points, IVF above
    ivf_nlist: int | None = _f(None, ge=1)  # IVF lists; null: round(sqrt(points))
    ivf_nprobe: int = _f(2, ge=1)
    # null: ivf_nprobe probes. A recall@n in (0, 1]: after each IVF build, the fewest probes (ivf_nprobe,
    # doubled) whose recall against the exact Eq. 3 search on 256 of the indexed points reaches it
    ivf_recall_target: float | None = _f(None, gt=0, le=1)


@dataclass
class EbpConfig:
    """HER with Energy-Based Prioritization (``replay.kind=ebp``; Fetch object and Hand tasks).

    Example:
        >>> cfg = merge_config({"replay": {"kind": "ebp"}})
        >>> cfg.ebp.clip_energy, cfg.ebp.temperature, cfg.ebp.energy
        (0.5, 1.0, 'trajectory')
        >>> try:
        ...     merge_config({"ebp": {"energy": "kinetic"}})
        ... except ValueError as err:
        ...     print(err)
        Config field ebp.energy='kinetic' is unknown; expected one of ['trajectory', 'constant'].
    """

    clip_energy: float | None = _f(0.5, ge=0)  # upper clip of each transition energy; null: none
    temperature: float = _f(1.0, ge=0)  # episodes drawn with p ~ E^(1/(temperature + 0.01))
    # trajectory: EBP's energy | constant: one energy for all (= HER, a check)
    energy: str = _f("trajectory", choices=EBP_ENERGIES)
    # keep the first transition energy e_1 = clip(E_1) as the EBP code does; false: the sum from
    # t = 2 only, the energy of this library's EBP runs before 22 Dec 2026 (docs/method.md)
    include_first: bool = True


@dataclass
class CherConfig:
    """Curriculum-guided HER (``replay.kind=cher``); defaults follow the CHER code (128 -> 64).

    Example:
        >>> cfg = merge_config({"replay": {"kind": "cher"}, "cher": {"lambda_reset": "epoch"}})
        >>> cfg.cher.num_candidates, cfg.cher.num_selected, cfg.cher.lambda_reset
        (128, 64, 'epoch')
        >>> try:
        ...     merge_config({"cher": {"lambda_reset": "cycle"}})
        ... except ValueError as err:
        ...     print(err)
        Config field cher.lambda_reset='cycle' is unknown; expected one of ['never', 'epoch'].
    """

    num_candidates: int = _f(128, ge=1)
    num_selected: int = _f(64, ge=1)
    num_neighbours: int = _f(5, ge=1)  # k of the goals' nearest-neighbour graph
    lambda_growth: float = _f(1.0e-4, ge=0)  # lambda = (1 + growth)^learning_step
    # never: learning_step counts all run (lambda reaches ~400 at 60k updates) | epoch: restarts
    # every epoch (the CHER code)
    lambda_reset: str = _f("never", choices=CHER_LAMBDA_RESETS)
    stochastic: bool = True  # lazier-than-lazy greedy
    # items per stochastic greedy step; null: ceil(N/k ln(1/0.1)) = 5 (CHER code: 3)
    subset_size: int | None = _f(None, ge=1)
    symmetric: bool = True  # symmetrised kNN graph (CHER code: false, directed)
    self_similarity: bool = True  # each goal covers itself (CHER code: false)
    grouped: bool = True  # B/64 independent 128 -> 64 selections (CHER's size); false: one 2B -> B selection


@dataclass
class TrainerConfig:
    """The loop (``trainer.*``): epochs of ``cycles_per_epoch`` cycles, each collecting
    ``episodes_per_cycle`` episodes and running ``updates_per_cycle`` updates of
    ``batch_size``; the evaluation's episodes, envs and seed; checkpoints every N epochs.

    Example:
        >>> cfg = merge_config({"trainer": {"epochs": 10, "test_episodes": 200}})
        >>> cfg.trainer.epochs, cfg.trainer.cycles_per_epoch, cfg.trainer.test_episodes
        (10, 50, 200)
        >>> try:
        ...     merge_config({"trainer": {"batch_size": 0}})
        ... except ValueError as err:
        ...     print(err)
        Config field trainer.batch_size=0 is not allowed; expected a number >= 1.
    """

    epochs: int = _f(50, ge=1)
    cycles_per_epoch: int = _f(50, ge=1)
    episodes_per_cycle: int = _f(2, ge=1)
    updates_per_cycle: int = _f(40, ge=0)
    batch_size: int = _f(256, ge=1)
    test_episodes: int = _f(10, ge=1)
    # evaluation envs stepped together (one policy call per step); test_episodes % eval_envs == 0
    eval_envs: int = _f(1, ge=1)
    # null: eval env seeded seed+10000, its episodes run on | int: the same episodes at every evaluation,
    # for every method and seed
    eval_seed: int | None = _f(None, ge=0)
    checkpoint_every: int = _f(1, ge=0)  # epochs; 0 disables checkpoints


@dataclass
class LoggerConfig:
    """Where the metrics go (``logger.*``): the backends (CSV/JSON always written in the run
    folder; wandb offline by default), the wandb project, the run folder and the progress bar.

    Example:
        >>> cfg = merge_config({})
        >>> list(cfg.logger.backends), cfg.logger.wandb_mode
        (['csv', 'wandb'], 'offline')
        >>> try:
        ...     merge_config({"logger": {"wandb_mode": "shared"}})
        ... except ValueError as err:
        ...     print(str(err).split(";")[0])
        Config field logger.wandb_mode='shared' is unknown
    """

    backends: list[str] = _f(factory=lambda: ["csv", "wandb"], choices=BACKENDS, each=True)
    wandb_mode: str = _f("offline", choices=WANDB_MODES)  # offline (no account; `wandb sync` later) | online | disabled
    project: str = "torchrl-hcg"
    run_dir: str = "runs/${env.name}/${replay.kind}/seed${seed}_${now:%Y%m%d-%H%M%S}"
    progress: bool = True


@dataclass
class RecipeConfig:
    """The whole config of ``recipes/ddpg_hcg.py`` and :func:`~torchrl_hcg.trainers.build_trainer`.

    Example:
        >>> cfg = merge_config(RecipeConfig(seed=3))
        >>> cfg.seed, cfg.device, cfg.replay.kind, cfg.env.name
        (3, 'cpu', 'hcg', 'FetchReach-v4')
    """

    seed: int = 0
    # the learner's device: cpu | auto (cuda if available) | cuda | cuda:N; the envs stay on the cpu
    # (README.md, GPU); checked by check_device
    device: str = "cpu"
    threads: int = _f(1, ge=1)  # torch intra-op threads of the learner process
    # path of a run folder (or its checkpoint/) to continue; auto: logger.run_dir if it has one
    resume: str | None = None
    overwrite: bool = False  # true: a fresh run may replace the run already in logger.run_dir (else refused)
    env: EnvConfig = field(default_factory=EnvConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    explore: ExploreConfig = field(default_factory=ExploreConfig)
    hcg: HCGConfig = field(default_factory=HCGConfig)
    ebp: EbpConfig = field(default_factory=EbpConfig)
    cher: CherConfig = field(default_factory=CherConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)


def register_configs() -> None:
    """Stores :class:`RecipeConfig` in hydra's ConfigStore as ``ddpg_hcg_schema`` (the
    recipe's yaml lists it first in its defaults). Safe to call more than once."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=RecipeConfig)


def _schema_field(dotted: str) -> dataclasses.Field | None:
    """The schema's field of a dotted key (``model.hidden[0]`` -> ``ModelConfig.hidden``)."""
    node: Any = RecipeConfig
    found = None
    for part in dotted.split("[")[0].split("."):
        fields = {f.name: f for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else {}
        found = fields.get(part)
        if found is None:
            return None
        node = found.default_factory if found.default_factory is not dataclasses.MISSING else None
    return found


def _describe(err: OmegaConfBaseException) -> str:
    msg = str(err).split("\n")[0].strip()
    key = getattr(err, "full_key", None) or "?"
    f = _schema_field(key)
    if f is None:
        return f"Config field {key}: {msg}"
    what = f"{f.type}"
    if f.metadata:
        what += (", each " if f.metadata.get("each") else ", ") + _allowed(f.metadata)
    return f"Config field {key}: {msg.rstrip('.')}; expected {what}."


def merge_config(cfg: Any = None) -> DictConfig:
    """``cfg`` (a dict, a DictConfig or a :class:`RecipeConfig`) on top of the schema's
    defaults, type-checked and with every field's allowed values checked
    (:func:`check_fields`).

    Raises:
        ValueError: naming the dotted field, the value and what it allows, for an unknown
            key, a value of the wrong type or one outside the field's choices or range.
    """
    base = OmegaConf.structured(RecipeConfig)
    try:
        merged = OmegaConf.merge(base, cfg if cfg is not None else {})
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        if type(err).__name__ == "ConfigKeyError" and key:
            raise ValueError(
                f"Config field {key} is unknown (not in the schema, torchrl_hcg/trainers/config.py); "
                f"check its spelling."
            ) from err
        raise ValueError(_describe(err)) from err
    check_fields(merged)
    check_device(merged.device)
    return merged


def _device_error(value: Any, why: str, hint: str = "") -> ValueError:
    return ValueError(f"Config field device={value!r}{why}; allowed: {', '.join(DEVICES)}{hint}.")


def check_device(value: Any) -> None:
    """Checks a ``device`` value: ``cpu``, ``auto``, ``cuda`` or ``cuda:N``, the CUDA ones
    only where CUDA is available and ``N`` names one of the GPUs. Nothing is initialised on
    the GPU (``torch.cuda.is_available`` and ``device_count`` only).

    Raises:
        ValueError: naming the field, the value and what is allowed.

    Examples:
        >>> check_device("cpu"); check_device("auto")
        >>> try:
        ...     check_device("tpu")
        ... except ValueError as err:
        ...     print(err)
        Config field device='tpu' is unknown; allowed: cpu, auto, cuda, cuda:N.
    """
    if not isinstance(value, str) or not (value in ("cpu", "auto", "cuda") or _CUDA_N.fullmatch(value)):
        raise _device_error(value, " is unknown")
    if value in ("cpu", "auto"):
        return
    if not torch.cuda.is_available():
        raise _device_error(value, ": CUDA is not available (torch.cuda.is_available() is False)",
                            " (cuda and cuda:N need a CUDA GPU; auto falls back to cpu)")
    match = _CUDA_N.fullmatch(value)
    count = torch.cuda.device_count()
    if match is not None and int(match.group(1)) >= count:
        raise _device_error(value, f": this machine has {count} CUDA device{'s' if count != 1 else ''} "
                                   f"(cuda:0 to cuda:{count - 1})")


def resolve_device(value: str | torch.device) -> torch.device:
    """The :class:`torch.device` of a ``device`` value (:func:`check_device`): ``auto`` is
    ``cuda`` when CUDA is available, else ``cpu``.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
        True
    """
    if isinstance(value, torch.device):
        return value
    check_device(value)
    if value == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(value)


def _allowed(meta: Mapping) -> str:
    if "choices" in meta:
        return f"one of {list(meta['choices'])}"
    parts = []
    for op, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
        if op in meta:
            parts.append(f"{sym} {meta[op]}")
    text = "a number " + " and ".join(parts) if parts else "a number"
    if meta.get("words"):
        text += " or " + " or ".join(repr(w) for w in meta["words"])
    return text


def _ok(value: Any, meta: Mapping) -> bool:
    if "choices" in meta:
        return any(value is c or (not isinstance(c, bool) and not isinstance(value, bool) and value == c)
                   for c in meta["choices"])
    if isinstance(value, str):
        return value in meta.get("words", ())
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        return False
    return not (("ge" in meta and value < meta["ge"]) or ("gt" in meta and value <= meta["gt"])
                or ("le" in meta and value > meta["le"]) or ("lt" in meta and value >= meta["lt"]))


def check_fields(cfg: DictConfig, schema: type = RecipeConfig, prefix: str = "") -> None:
    """Checks every field of a merged config against the choices or range its schema field
    declares (``None`` passes where the field's type allows it).

    Raises:
        ValueError: ``Config field <dotted>=<value> is unknown; expected one of [...]`` for a
            choice, ``... is not allowed; expected <range>`` otherwise.
    """
    for f in dataclasses.fields(schema):
        dotted = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(f.default_factory if f.default_factory is not dataclasses.MISSING else None):
            check_fields(cfg[f.name], f.default_factory, dotted + ".")
            continue
        meta = f.metadata
        if not meta:
            continue
        value = cfg[f.name]
        if value is None:
            continue
        values = list(value) if meta.get("each") and isinstance(value, (list, ListConfig)) else [value]
        for v in values:
            if not _ok(v, meta):
                shown = list(value) if isinstance(value, (list, ListConfig)) else value
                what = _allowed(meta)
                if meta.get("each"):
                    what = "a list of items each " + what
                verdict = "is unknown" if "choices" in meta and not meta.get("each") else "is not allowed"
                raise ValueError(f"Config field {dotted}={shown!r} {verdict}; expected {what}.")


register_configs()  # importing the schema makes `ddpg_hcg_schema` composable (the recipe's yaml lists it)
