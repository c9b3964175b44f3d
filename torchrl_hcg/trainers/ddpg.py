"""The training loop of baselines HER: epochs × cycles × (collect episodes, then gradient steps)."""
from __future__ import annotations

import itertools
import logging
import random
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from torchrl_hcg.data.her import HERSampler
from torchrl_hcg.envs.goal_env import env_rng_state, set_env_rng_state
from torchrl_hcg.modules.exploration import GaussianEpsilonExploration
from torchrl_hcg.modules.models import GoalNormalizer
from torchrl_hcg.objectives.ddpg import GoalDDPGLoss
from torchrl_hcg.trainers.checkpoint import (
    CheckpointDir,
    CorruptCheckpointError,
    dump_replay_buffer,
    load_replay_buffer,
    load_state,
    non_finite_tensors,
    save_state,
    verify_generation,
)
from torchrl_hcg.trainers.finite import NonFiniteError, check_cycle, check_episodes, check_parameters
from torchrl_hcg.trainers.overlap import COLLECTIONS, BackgroundCollection

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------- hooks
# A trainer hook implements any of the protocols below (each method is optional: a hook
# has the ones it needs); the trainer calls each method at its point of the loop. A hook
# with ``state_dict`` must have ``load_state_dict``: what is saved is restored.
@runtime_checkable
class AfterExtendHook(Protocol):
    """Called after each cycle's episodes ``[n, T]`` are stored and the normaliser updated."""

    def after_extend(self, trainer: GoalDDPGTrainer, episodes: TensorDictBase) -> None: ...


@runtime_checkable
class BeforeUpdateHook(Protocol):
    """Called before each cycle's gradient steps."""

    def before_update(self, trainer: GoalDDPGTrainer) -> None: ...


@runtime_checkable
class AfterCycleHook(Protocol):
    """Called after each cycle's gradient steps and target update (and the policy sync)."""

    def after_cycle(self, trainer: GoalDDPGTrainer) -> None: ...


@runtime_checkable
class AfterTargetUpdateHook(Protocol):
    """Called after each step of the target networks: once per cycle after its gradient steps
    (the default), or after every ``target_update_every``-th gradient step, inside the cycle.
    What is computed from the target networks (e.g. HCG's cached neighbour values) is stale
    from here on."""

    def after_target_update(self, trainer: GoalDDPGTrainer) -> None: ...


@runtime_checkable
class MetricsHook(Protocol):
    """Adds its metrics to each epoch's logged metrics."""

    def metrics(self) -> dict[str, float]: ...


@runtime_checkable
class StatefulHook(Protocol):
    """Saved in (``state_dict``: plain data, see
    :func:`~torchrl_hcg.trainers.checkpoint.save_state`) and restored from
    (``load_state_dict``) the trainer's checkpoints."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


#: what ``GoalDDPGTrainer(hooks=[...])`` takes: objects implementing one or more of these
#: protocols (e.g. :class:`~torchrl_hcg.trainers.hcg.HCGHook`: all but ``before_update``)
TrainerHook = (AfterExtendHook | BeforeUpdateHook | AfterTargetUpdateHook | AfterCycleHook | MetricsHook
               | StatefulHook)
HOOK_PROTOCOLS = (AfterExtendHook, BeforeUpdateHook, AfterTargetUpdateHook, AfterCycleHook, MetricsHook, StatefulHook)
HOOK_METHODS = ("after_extend", "before_update", "after_target_update", "after_cycle", "metrics",
                "state_dict/load_state_dict")


def check_hook(hook: Any) -> Any:
    """Returns ``hook`` if it implements at least one of :data:`HOOK_PROTOCOLS` and, having
    ``state_dict``, also ``load_state_dict``; raises ``TypeError`` naming what is missing.

    Examples:
        >>> class Counter:
        ...     def __init__(self):
        ...         self.cycles = 0
        ...     def after_cycle(self, trainer):
        ...         self.cycles += 1
        >>> isinstance(check_hook(Counter()), AfterCycleHook)
        True
        >>> class SavesOnly:
        ...     def state_dict(self):
        ...         return {}
        >>> check_hook(SavesOnly())
        Traceback (most recent call last):
        ...
        TypeError: Trainer hook SavesOnly has state_dict but no load_state_dict: its state would never be restored.
    """
    name = type(hook).__name__
    if callable(getattr(hook, "state_dict", None)) and not isinstance(hook, StatefulHook):
        raise TypeError(f"Trainer hook {name} has state_dict but no load_state_dict: its state would never be "
                        "restored.")
    if not isinstance(hook, HOOK_PROTOCOLS):
        raise TypeError(f"Trainer hook {name} implements none of the hook methods ({', '.join(HOOK_METHODS)}).")
    return hook


@dataclass
class LoopConfig:
    """Loop sizes; defaults are baselines HER with one worker (an epoch = 100 episodes)."""

    epochs: int = 50
    cycles_per_epoch: int = 50
    episodes_per_cycle: int = 2
    updates_per_cycle: int = 40
    batch_size: int = 256
    test_episodes: int = 10
    norm_samples_per_episode: int | None = None  # None: T per episode, as baselines
    checkpoint_every: int = 1  # epochs; 0 disables
    # collect with uniformly random actions while fewer env steps than this are stored (mrl's initial_explore)
    initial_random_steps: int = 0
    # one target update every this many gradient steps; None: once per cycle, after its updates (baselines)
    target_update_every: int | None = None

    def validate(self) -> None:
        for name in ("epochs", "cycles_per_epoch", "episodes_per_cycle", "batch_size", "test_episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"trainer.{name} must be a positive int, got {value!r}.")
        if self.updates_per_cycle < 0:
            raise ValueError(f"trainer.updates_per_cycle must be >= 0, got {self.updates_per_cycle}.")
        if not isinstance(self.initial_random_steps, int) or self.initial_random_steps < 0:
            raise ValueError(f"explore.initial_random_steps must be an int >= 0, got {self.initial_random_steps!r}.")
        every = self.target_update_every
        if every is not None and (not isinstance(every, int) or every <= 0):
            raise ValueError(f"optim.target_update_every must be a positive int or null, got {every!r}.")


@dataclass
class Counters:
    """Global counts, logged with every metric and restored on resume."""

    epoch: int = 0
    cycle: int = 0
    env_steps: int = 0
    episodes: int = 0
    grad_steps: int = 0
    wall_time: float = 0.0
    history: list = field(default_factory=list)


@torch.no_grad()
def evaluate_episodes(env: EnvBase, policy: Callable, horizon: int, episodes: int) -> dict[str, float]:
    """``episodes`` rollouts of ``policy`` on ``env`` of ``horizon`` steps each, from resets.

    ``env`` may be batched (e.g. a :class:`~torchrl.envs.SerialEnv` of ``n`` envs): the
    policy is then called once per step for all of them and ``episodes`` must be a
    multiple of ``n``. Episodes end only by truncation at ``horizon`` (the goal tasks).
    A policy module on another device than ``env`` (a GPU actor, the cpu envs) gets each
    step moved to its device and the action back (TorchRL's ``rollout(auto_cast_to_device=True)``).

    Returns the means over the episodes of ``eval/success_rate`` (success read at the last
    step, as baselines), ``eval/success_any`` (the goal reached at some step, the paper's
    "achieved in an episode") and ``eval/return``.

    Examples:
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl_hcg.envs import make_goal_env
        >>> env = SerialEnv(2, lambda: make_goal_env("PointMassGoal-v0", seed=0))
        >>> out = evaluate_episodes(env, lambda td: td.set("action", td["desired_goal"] * 0), 50, 4)
        >>> sorted(out), out["eval/return"] <= 0
        (['eval/return', 'eval/success_any', 'eval/success_rate'], True)
        >>> env.close()
    """
    width = int(env.batch_size.numel()) if len(env.batch_size) else 1
    if episodes % width:
        raise ValueError(f"{episodes} evaluation episodes are not a multiple of the {width} evaluation envs.")
    policy_device = _module_device(policy)
    cast = policy_device is not None and env.device is not None and policy_device != env.device
    last, anywhere, returns = [], [], []
    for _ in range(episodes // width):
        roll = env.rollout(horizon, policy, break_when_any_done=width == 1, auto_cast_to_device=cast)
        success = roll.get(("next", "is_success")).float()  # [..., T, 1]
        last.append(success[..., -1, :].reshape(-1))
        anywhere.append(success.amax(-2).reshape(-1))
        returns.append(roll.get(("next", "reward")).sum(-2).reshape(-1))
    return {
        "eval/success_rate": torch.cat(last).double().mean().item(),
        "eval/success_any": torch.cat(anywhere).double().mean().item(),
        "eval/return": torch.cat(returns).double().mean().item(),
    }


def _module_device(module: Any) -> torch.device | None:
    """The device of a module's first parameter (or buffer); ``None`` for a module without
    tensors or a plain callable.

    Examples:
        >>> _module_device(torch.nn.Linear(2, 2)), _module_device(lambda td: td)
        (device(type='cpu'), None)
    """
    if not isinstance(module, torch.nn.Module):
        return None
    tensor = next(itertools.chain(module.parameters(), module.buffers()), None)
    return None if tensor is None else tensor.device


def _is_multi(collector: Any) -> bool:
    """Whether ``collector`` runs its envs in worker processes (TorchRL's multi collectors)."""
    return getattr(collector, "num_workers", None) is not None and hasattr(collector, "map_fn")


def resume_seed(seed: int, episodes: int) -> int:
    """The seed of a run's training envs after resuming at ``episodes`` collected episodes:
    a fixed function of both, so a resume is reproducible and does not restart the
    envs' goal sequence from ``seed``.

    Examples:
        >>> resume_seed(0, 400) == resume_seed(0, 400), resume_seed(0, 400) != resume_seed(0, 800)
        (True, True)
    """
    return int(np.random.SeedSequence([int(seed), int(episodes)]).generate_state(1)[0] % 2**31)


def split_episodes(batch: TensorDictBase, horizon: int) -> TensorDictBase:
    """Reshapes a collector batch into whole episodes ``[n, T]`` and checks the alignment.

    Raises if the batch does not consist of whole episodes that start at step 0 (the
    episode buffer stores rows of exactly ``T`` steps).
    """
    flat = batch.reshape(-1)
    if flat.numel() % horizon:
        raise RuntimeError(
            f"A collector batch of {flat.numel()} steps is not a whole number of episodes of T={horizon}."
        )
    eps = flat.reshape(flat.numel() // horizon, horizon)
    ids = eps.get(("collector", "traj_ids"), None)
    if ids is not None and not bool((ids == ids[:, :1]).all()):
        raise RuntimeError(
            "The collector batch is not aligned to episodes (a trajectory id changes inside a row of "
            f"T={horizon} steps). Episodes must end only by truncation at T."
        )
    steps = eps.get("step_count", None)
    if steps is not None and not bool((steps[:, 0] == 0).all()):
        raise RuntimeError("The collector batch is not aligned to episodes: a row does not start at step 0.")
    return eps.exclude("collector")


class GoalDDPGTrainer:
    """DDPG + HER training loop of baselines, written over TorchRL parts.

    Every cycle collects ``episodes_per_cycle`` whole episodes with the (exploring)
    collector, stores them in the episode buffer, updates the normaliser from relabelled
    samples of the new episodes, then runs ``updates_per_cycle`` gradient steps on
    batches sampled from the buffer and moves the target networks once (polyak). After
    each epoch it evaluates the deterministic policy on ``eval_env`` (success read at the
    last step), logs, and writes a checkpoint from which :meth:`load_checkpoint` resumes
    with the same counters, buffer contents, sampler state, RNG states and evaluation
    env generator (so a resumed run evaluates on the episodes an uninterrupted one
    would). The training envs live in the collector (worker processes for several
    workers); the checkpoint holds the random state their last reset started from and
    the workers' torch generators (:class:`~torchrl_hcg.envs.reset_state.ReplayableReset`),
    and a resume puts them back and resets the envs, so the resumed run collects the
    uninterrupted run's episodes with its exploration noise. Envs that do not record it
    (or a checkpoint from before) are reseeded from ``seed`` and the number of episodes
    collected (:func:`resume_seed`) instead, so that a resume does not replay the goals
    of the run's first episodes.

    With ``collection="overlap"`` the collector (its own processes, or Ray actors) gathers
    cycle ``k + 1``'s episodes while the learner runs cycle ``k``'s gradient steps: they are
    collected with the network weights of before those steps (one cycle behind; the
    normaliser includes cycle ``k``'s episodes, as in ``sync``), except the first cycle of
    each epoch, collected with the current weights (nothing is collected across an
    evaluation and checkpoint). Episodes, counters, hooks and NaN checks are as in ``sync``.
    A checkpoint taken while a batch is in flight (``save_checkpoint`` from ``on_cycle``)
    first waits for it and saves it, unstored, with the state: the resumed run stores it as
    the next cycle's, so no episode is lost or stored twice. An overlapped run is
    deterministic for its seed, and a resume continues it with the same episodes on the
    local backend in our tests, but that is not guaranteed (a Ray cluster's actors, for one,
    need not be rebuilt in the same order): compare such runs as statistics, not bit for bit.
    The per-epoch metric ``time/collect_wait_s`` (both modes) is the mean time per cycle the
    learner waited for its episodes: in ``sync`` the whole collection, in ``overlap`` the
    part of it the previous cycle's updates did not hide.

    Args:
        collector: an iterable TorchRL collector yielding ``episodes_per_cycle·T`` steps.
        replay_buffer: the episode buffer (:func:`~torchrl_hcg.data.make_episode_buffer`).
        loss: :class:`~torchrl_hcg.objectives.GoalDDPGLoss` (or a subclass).
        normalizer: the normaliser shared by actor and critic.
        eval_env: a separate env for deterministic evaluation.
        policy: the deterministic actor used for evaluation.
        horizon: the episode length ``T``.

    Keyword Args:
        config: :class:`LoopConfig`.
        polyak: target update ``θ' ← polyak·θ' + (1 - polyak)·θ`` (baselines 0.95).
        actor_lr, critic_lr: Adam learning rates (baselines 1e-3).
        run_logger: a :class:`~torchrl_hcg.utils.RunLogger` (optional).
        run_dir: where checkpoints and the plot go.
        on_cycle, on_epoch: callbacks (progress bars live in recipes).
        seed: the run's seed; with it, :meth:`load_checkpoint` reseeds the collector's
            envs when the checkpoint holds no reset state for them (see above). ``None``
            leaves them as built.
        eval_seed: reseed ``eval_env`` with it before every evaluation (the same episodes
            each time); ``None`` lets its generator run on (and saves it in checkpoints).
        hooks: :data:`TrainerHook` objects, each implementing any of
            :class:`AfterExtendHook` (``after_extend(trainer, episodes)``),
            :class:`BeforeUpdateHook` (``before_update(trainer)``),
            :class:`AfterTargetUpdateHook` (``after_target_update(trainer)``, after each step of
            the target networks), :class:`AfterCycleHook` (``after_cycle(trainer)``),
            :class:`MetricsHook` (``metrics() -> dict``) and :class:`StatefulHook`
            (``state_dict``/``load_state_dict``, saved in and restored from checkpoints), e.g.
            :class:`~torchrl_hcg.trainers.hcg.HCGHook`; checked by
            :func:`check_hook`.
        fused: ``torch.optim.Adam(fused=True)``: one kernel per optimiser step (about half
            the step's time on a CPU), equal to the default single-tensor Adam up to
            rounding (not bit-identical). False (default) keeps the single-tensor Adam.
        sample_block: draw the cycle's ``updates_per_cycle`` batches as one
            ``replay_buffer.sample(updates_per_cycle * batch_size)`` before the first
            gradient step and train on its consecutive slices. Same distribution, fewer
            calls, but not the default's per-batch draw order (False, default). A loss
            with a ``prefetch(tensordict)`` method (:class:`~torchrl_hcg.objectives.HCGDDPGLoss`)
            is given the slices up to each target update at once (the neighbour search
            and the neighbours' target values in one call each). A sampler
            with per-step state must count the call as ``updates_per_cycle`` steps
            (:class:`~torchrl_hcg.data.CHERSampler`'s ``step_batch_size``, which the
            builder sets).
        compile: ``torch.compile`` the loss's network calls (forward and backward) and the
            two optimiser steps (see ``benchmarks/throughput.py`` for when it wins).
        device: the learner's device (networks, replay storage, loss); ``None`` (default) is
            the device of the loss's parameters. Collected episodes not already there (a
            collector storing elsewhere) are moved to it before they are stored; the
            evaluation rollouts move each step from ``eval_env``'s device to the policy's.
        collection: ``"sync"`` (default: collect, then train; the exact loop) or
            ``"overlap"`` (collect the next cycle's episodes while training; see above).
            ``overlap`` needs a collector whose envs run outside this process and that
            holds its own copy of the weights (:func:`~torchrl_hcg.trainers.builder.make_collector`
            with ``collection="overlap"``), given ``collector_policy``.
        collector_policy: the learner's module whose weights and buffers :meth:`sync_policy`
            sends to a collector holding its own copy of the policy
            (``collector.update_policy_weights_(collector_policy)``): an overlapped or a Ray
            collector. ``None`` (default): ``update_policy_weights_()``, for a collector
            sharing the learner's policy (in-process, or multiprocess with shared memory).

    Examples:
        >>> from torchrl_hcg.trainers import build_trainer
        >>> cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "her", "size": 2000},
        ...        "model": {"hidden": [16]}, "trainer": {"epochs": 1, "cycles_per_epoch": 1, "updates_per_cycle": 2,
        ...        "batch_size": 16, "test_episodes": 1}}
        >>> trainer = build_trainer(cfg)  # a GoalDDPGTrainer wired from the config
        >>> type(trainer).__name__, trainer.horizon
        ('GoalDDPGTrainer', 25)
        >>> metrics = trainer.train()[-1]  # one epoch of one cycle: 2 episodes of T=25 steps, 2 gradient steps
        >>> metrics["epoch"], metrics["env_steps"], metrics["episodes"], metrics["grad_steps"]
        (1, 50, 2, 2)
        >>> len(trainer.replay_buffer), -25.0 <= metrics["eval/return"] <= 0.0  # a reward of -1 or 0 per step
        (50, True)
        >>> trainer.collector.shutdown()
    """

    def __init__(
        self,
        *,
        collector: Any,
        replay_buffer: TensorDictReplayBuffer,
        loss: GoalDDPGLoss,
        normalizer: GoalNormalizer,
        eval_env: EnvBase,
        policy: Callable,
        horizon: int,
        config: LoopConfig | None = None,
        polyak: float = 0.95,
        actor_lr: float = 1e-3,
        critic_lr: float = 1e-3,
        run_logger: Any = None,
        run_dir: str | Path | None = None,
        on_cycle: Callable[[GoalDDPGTrainer], None] | None = None,
        on_epoch: Callable[[GoalDDPGTrainer, dict], None] | None = None,
        hooks: list[TrainerHook] | None = None,
        seed: int | None = None,
        eval_seed: int | None = None,
        fused: bool = False,
        sample_block: bool = False,
        compile: bool = False,
        device: torch.device | str | None = None,
        collection: str = "sync",
        collector_policy: torch.nn.Module | None = None,
        exploration: GaussianEpsilonExploration | None = None,
    ) -> None:
        self.config = config or LoopConfig()
        self.config.validate()
        if self.config.initial_random_steps and exploration is None:
            raise ValueError("initial_random_steps > 0 needs the collector policy's exploration module "
                             "(exploration=GaussianEpsilonExploration(...)), whose random_only flag it sets.")
        self.exploration = exploration
        if not 0.0 <= polyak < 1.0:
            raise ValueError(f"polyak must be in [0, 1), got {polyak}.")
        if collection not in COLLECTIONS:
            raise ValueError(f"collection={collection!r} is unknown; expected one of {list(COLLECTIONS)}.")
        if collection == "overlap" and (collector_policy is None or not _is_multi(collector)):
            raise ValueError(
                "collection='overlap' needs a collector whose envs run in other processes (a multiprocess or Ray "
                "collector) holding its own copy of the policy, and the learner's collector_policy to send weights "
                "from: build it with make_collector(..., collection='overlap')."
            )
        self.collection = collection
        self.collector_policy = collector_policy
        self._background = BackgroundCollection()
        self._pending_batch: TensorDictBase | None = None  # collected, not yet stored (a checkpoint's batch in flight)
        self._wait_s = 0.0  # time the learner waited for episodes, this epoch
        self._collector_s = 0.0  # time the collector took for them (overlap: measured in the background)
        self.collector = collector
        self.replay_buffer = replay_buffer
        self.loss = loss
        self.normalizer = normalizer
        self.eval_env = eval_env
        self.policy = policy
        self.horizon = horizon
        self.polyak = polyak
        self.run_logger = run_logger
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.on_cycle = on_cycle
        self.on_epoch = on_epoch
        self.hooks: list[TrainerHook] = [check_hook(hook) for hook in hooks or []]
        self.seed = seed
        self.eval_seed = eval_seed
        self.counters = Counters()
        self.device = torch.device(device) if device is not None else _module_device(loss) or torch.device("cpu")
        self.target_updater = SoftUpdate(loss, eps=polyak)
        adam = {"fused": True} if fused else {}
        self.actor_optim = torch.optim.Adam(self._trainable(loss.actor_network_params), lr=actor_lr, **adam)
        self.critic_optim = torch.optim.Adam(self._trainable(loss.value_network_params), lr=critic_lr, **adam)
        self.sample_block = bool(sample_block)
        self._optim_step = self._optim_steps
        if compile:
            loss.compile_networks()
            self._optim_step = torch.compile(self._optim_steps)
        sampler = replay_buffer.sampler
        self.norm_sampler = sampler if isinstance(sampler, HERSampler) else HERSampler("future")
        self._iter: Iterator | None = None
        self._last_losses: dict[str, float] = {}

    @staticmethod
    def _trainable(params: TensorDictBase) -> list[torch.Tensor]:
        return [p for p in params.values(True, True) if p.requires_grad]

    def _optim_steps(self) -> None:
        self.critic_optim.step()
        self.actor_optim.step()

    # ------------------------------------------------------------------ steps
    def collect(self) -> TensorDictBase:
        """Collects one cycle of episodes, stores them, updates the normaliser.

        With ``collection="overlap"`` the episodes are those collected in the background
        since :meth:`collect_ahead` (collected now if none are in flight)."""
        t0 = time.perf_counter()
        batch = self._next_batch()
        self._wait_s += time.perf_counter() - t0
        episodes = split_episodes(batch, self.horizon)
        if episodes.device != self.device:  # a collector storing on another device than the learner's
            episodes = episodes.to(self.device)
        # before anything uses them: a NaN must not reach the buffer, the normaliser or the index
        check_episodes(self, episodes)
        self.replay_buffer.extend(episodes)
        n = episodes.shape[0]
        per_ep = self.config.norm_samples_per_episode or self.horizon
        with torch.no_grad():
            self.normalizer.update_from(self.norm_sampler.relabel_episodes(episodes, n * per_ep))
        self.counters.env_steps += episodes.numel()
        self.counters.episodes += n
        for hook in self.hooks:
            if isinstance(hook, AfterExtendHook):
                hook.after_extend(self, episodes)
        self._train_success = episodes.get(("next", "is_success"))[:, -1].float().mean().item()
        return episodes

    def _set_exploration_phase(self) -> bool:
        """``random_only`` on the exploration module while fewer than ``initial_random_steps``
        env steps were collected (a no-op without the phase). Returns whether it changed."""
        steps = self.config.initial_random_steps
        if not steps:
            return False
        random_phase = self.counters.env_steps < steps
        if self.exploration.random_only == random_phase:
            return False
        if not random_phase:
            logger.info("initial random exploration over after %d env steps (explore.initial_random_steps=%d)",
                        self.counters.env_steps, steps)
        self.exploration.random_only = random_phase
        return True

    def _next_batch(self) -> TensorDictBase:
        # the learner's module first (an in-process collector reads it); a changed flag is sent to
        # worker copies before they collect (a resumed run, or a built collector's first cycle)
        if self._set_exploration_phase() and self.collection == "sync":
            self.sync_policy()
        if self._pending_batch is not None:  # collected before a checkpoint, stored now
            batch, self._pending_batch = self._pending_batch, None
            return batch
        if self.collection == "sync":
            if self._iter is None:
                if self.collector_policy is not None:  # remote copies of the policy: the learner's weights first
                    self.sync_policy()
                self._iter = iter(self.collector)
            t0 = time.perf_counter()
            batch = next(self._iter)
            self._collector_s += time.perf_counter() - t0
            return batch
        if not self._background.in_flight:
            self.collect_ahead()
        batch, seconds = self._background.wait()
        self._collector_s += seconds
        return batch

    def collect_ahead(self) -> None:
        """Sends the current weights to the collector and starts collecting the next cycle's
        episodes in the background (``collection="overlap"``); :meth:`collect` takes them.

        Raises:
            RuntimeError: with ``collection="sync"``, or a batch is already in flight.

        Examples:
            >>> from torchrl_hcg.trainers import build_trainer
            >>> trainer = build_trainer({"env": {"name": "PointMassGoal-v0", "collection": "overlap"},
            ...     "replay": {"size": 2000}, "model": {"hidden": [16]},
            ...     "trainer": {"updates_per_cycle": 2, "batch_size": 16, "test_episodes": 1}})
            >>> trainer.collect().shape  # nothing in flight: collected now
            torch.Size([2, 25])
            >>> trainer.collect_ahead()  # the worker collects the next episodes ...
            >>> sorted(trainer.update())[:2]  # ... while this process trains
            ['action_l2', 'actor_q']
            >>> trainer.collect().shape, trainer.counters.episodes  # waits for them
            (torch.Size([2, 25]), 4)
            >>> trainer.collector.shutdown()
        """
        if self.collection != "overlap":
            raise RuntimeError("collect_ahead() needs collection='overlap'.")
        if self._pending_batch is not None:
            raise RuntimeError("A collected batch waits to be stored: collect() it first.")
        self.sync_policy()  # nothing is in flight: the workers read the new weights from their next step on
        if self._iter is None:
            self._iter = iter(self.collector)
        self._background.start(self._iter)

    def _drain(self) -> None:
        """Waits for the batch in flight and keeps it, unstored, for the next :meth:`collect`
        (and for :meth:`state_dict`): nothing is collected behind the state's back."""
        if self._background.in_flight:
            self._pending_batch, seconds = self._background.wait()
            self._collector_s += seconds

    def _drop_in_flight(self) -> None:
        """Waits for the batch in flight (if any) and discards it: its episodes are collected
        again (after a rewind of the envs) or never used (the run stopped)."""
        if self._background.in_flight:
            try:
                self._background.wait()
            except Exception as err:  # noqa: BLE001 - the run is stopping or rewinding anyway
                logger.debug("the discarded batch in flight failed: %s", err)
        self._pending_batch = None

    def update(self) -> dict[str, float]:
        """``updates_per_cycle`` gradient steps, then one target-network update (or one after every
        ``target_update_every``-th gradient step), each followed by the hooks' ``after_target_update``."""
        for hook in self.hooks:
            if isinstance(hook, BeforeUpdateHook):
                hook.before_update(self)
        outs: list[TensorDictBase] = []
        masks: list[torch.Tensor] = []
        n, size = self.config.updates_per_cycle, self.config.batch_size
        every = self.config.target_update_every
        block = None
        if self.sample_block and n:
            with warnings.catch_warnings():  # TorchRL warns that n * size differs from the buffer's batch_size
                warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
                block = self.replay_buffer.sample(n * size)  # one call; each step trains on a slice (a view)
        prefetch = getattr(self.loss, "prefetch", None) if block is not None else None
        segment, seg_start = block, 0
        for i in range(n):
            if prefetch is not None and (i == 0 or (every is not None and self.counters.grad_steps % every == 0)):
                # the steps up to the next target update share the target networks: a loss
                # with a prefetch (HCG's) prepares their batches in one call
                stop = n if every is None else min(n, i + every - self.counters.grad_steps % every)
                segment, seg_start = prefetch(block[i * size:stop * size]), i
            if block is not None:
                batch = segment[(i - seg_start) * size:(i - seg_start + 1) * size]
            else:
                batch = self.replay_buffer.sample(size)
            out = self.loss(batch)
            self.critic_optim.zero_grad(set_to_none=True)
            self.actor_optim.zero_grad(set_to_none=True)
            # the actor loss sees detached critic parameters and the critic targets carry no
            # gradient, so one backward gives each network exactly its own gradient
            (out["loss_value"] + out["loss_actor"]).backward()
            self._optim_step()
            self.counters.grad_steps += 1
            every = self.config.target_update_every
            if every is not None and self.counters.grad_steps % every == 0:
                self._step_targets()
            outs.append(out.detach())
            mask = batch.get(self.norm_sampler.mask_key, None)
            if mask is not None:
                masks.append(mask)
        if n:
            if self.config.target_update_every is None:
                self._step_targets()
            # one conversion per cycle, not one per metric and step
            means = {
                k: torch.stack([o[k] for o in outs]).float().nanmean().item()
                for k, v in outs[0].items()
                if v.numel() == 1
            }
            if masks:
                means["relabel_fraction"] = torch.cat(masks).float().mean().item()
            self._last_losses = means
        return self._last_losses

    def _step_targets(self) -> None:
        self.target_updater.step()
        for hook in self.hooks:
            if isinstance(hook, AfterTargetUpdateHook):
                hook.after_target_update(self)

    def sync_policy(self) -> None:
        """Sends the new weights and normaliser statistics to the collector's workers
        (a no-op for an in-process collector, which uses the trainer's policy object): those
        of ``collector_policy`` when the collector holds its own copy of the policy."""
        self._set_exploration_phase()  # sent with the weights to worker copies
        update = getattr(self.collector, "update_policy_weights_", None)
        if update is None:
            return
        if self.collector_policy is not None:
            update(self.collector_policy)
        else:
            update()

    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """``test_episodes`` deterministic episodes on ``eval_env`` (see :func:`evaluate_episodes`);
        with ``eval_seed`` the env is reseeded first, so every evaluation (of every method and
        seed sharing ``eval_seed``) plays the same episodes."""
        if self.eval_seed is not None:  # the same evaluation episodes at every evaluation
            self.eval_env.set_seed(self.eval_seed)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return evaluate_episodes(self.eval_env, self.policy, self.horizon, self.config.test_episodes)

    # ------------------------------------------------------------------ loop
    def train(self) -> list[dict]:
        """Runs the loop up to ``config.epochs`` epochs and returns the per-epoch metrics."""
        try:
            return self._train()
        except BaseException:
            self._drop_in_flight()  # no collector thread is left running behind an error
            raise

    def _train(self) -> list[dict]:
        cfg = self.config
        overlap = self.collection == "overlap"
        while self.counters.epoch < cfg.epochs:
            t0 = time.perf_counter()
            t_collect = t_update = 0.0
            self._wait_s = self._collector_s = 0.0
            cycles0 = self.counters.cycle
            steps0, grads0 = self.counters.env_steps, self.counters.grad_steps
            while self.counters.cycle < cfg.cycles_per_epoch:
                tc = time.perf_counter()
                self.collect()  # checks the new episodes for NaN before storing them
                tu = time.perf_counter()
                if overlap and self.counters.cycle < cfg.cycles_per_epoch - 1:
                    self.collect_ahead()  # the next cycle's episodes, with the weights of before these updates
                losses = self.update()
                check_cycle(self, losses, None)  # losses, targets, parameters: a NaN stops the run here
                if not overlap:
                    self.sync_policy()
                te = time.perf_counter()
                for hook in self.hooks:
                    if isinstance(hook, AfterCycleHook):
                        hook.after_cycle(self)
                t_collect += tu - tc
                t_update += te - tu
                self.counters.cycle += 1
                if self.on_cycle is not None:
                    self.on_cycle(self)
            # the policy evaluated and checkpointed below is finite (hooks and callbacks ran since)
            check_parameters(self)
            metrics = self.evaluate()
            bad = [f"{k}={v}" for k, v in metrics.items() if not np.isfinite(v)]
            if bad:
                raise NonFiniteError(
                    f"Non-finite evaluation {', '.join(bad)} in epoch {self.counters.epoch + 1}: the run stops; "
                    "no checkpoint of this epoch is written."
                )
            self.counters.epoch += 1
            self.counters.cycle = 0
            elapsed = time.perf_counter() - t0
            self.counters.wall_time += elapsed
            cycles = max(cfg.cycles_per_epoch - cycles0, 1)
            collector_s = self._collector_s if overlap else t_collect
            metrics.update(
                {
                    "epoch": self.counters.epoch,
                    "env_steps": self.counters.env_steps,
                    "episodes": self.counters.episodes,
                    "grad_steps": self.counters.grad_steps,
                    "wall_time": self.counters.wall_time,
                    "train/success_rate": getattr(self, "_train_success", float("nan")),
                    "time/env_steps_per_s": (self.counters.env_steps - steps0) / max(collector_s, 1e-9),
                    "time/updates_per_s": (self.counters.grad_steps - grads0) / max(t_update, 1e-9),
                    "time/epoch_s": elapsed,
                    "time/collect_wait_s": self._wait_s / cycles,
                    **{f"train/{k}": v for k, v in self._last_losses.items()},
                }
            )
            for hook in self.hooks:
                if isinstance(hook, MetricsHook):
                    metrics.update(hook.metrics())
            self.counters.history.append(metrics)
            if self.run_logger is not None:
                self.run_logger.log(metrics, step=self.counters.env_steps)
            self._write_plot()
            if self.run_dir is not None and cfg.checkpoint_every and self.counters.epoch % cfg.checkpoint_every == 0:
                self.save_checkpoint(self.run_dir)
            if self.on_epoch is not None:
                self.on_epoch(self, metrics)
        return self.counters.history

    def _write_plot(self) -> None:
        if self.run_dir is None:
            return
        from torchrl_hcg.utils.plotting import plot_success

        path = plot_success(self.counters.history, self.run_dir / "success_rate.png", title=str(self.run_dir.name))
        if self.run_logger is not None and self.counters.epoch == self.config.epochs:
            self.run_logger.log_image("success_rate_plot", path, step=self.counters.env_steps)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The trainer's state: tensors, numbers, strings and containers of them (numpy RNG
        states included, converted by :func:`~torchrl_hcg.trainers.checkpoint.save_state`),
        so that a checkpoint loads with ``torch.load(weights_only=True)``. A batch being
        collected in the background is waited for first and saved unstored
        (``pending_batch``): the next :meth:`collect` (or a resumed run's) stores it."""
        self._drain()
        pending = self._pending_batch
        return {
            "pending_batch": None if pending is None else {
                "data": pending.to_dict(), "batch_size": list(pending.batch_size)},
            "loss": self.loss.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "target_updater": self.target_updater.state_dict(),
            "counters": asdict(self.counters),
            "last_losses": self._last_losses,
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy": np.random.get_state(),
                "python": random.getstate(),
            },
            "hooks": [hook.state_dict() if isinstance(hook, StatefulHook) else None for hook in self.hooks],
            "eval_env_rng": self._eval_rng_state(),
            "collector_envs": self._collector_env_states(),
        }

    def _collector_env_states(self) -> dict | None:
        """The random state the training envs' last reset started from, per collector worker
        (:class:`~torchrl_hcg.envs.reset_state.ReplayableReset`): with it a resume makes the
        same next episodes as the uninterrupted run. ``None`` for envs that do not record it
        (the resume then reseeds them, :func:`resume_seed`)."""
        c = self.collector
        try:
            if _is_multi(c):  # worker processes: each its env and its own torch generator
                states, process_rng = c.map_fn("env.last_reset_state"), True
            else:  # the envs run in this process, whose torch generator is saved under "rng"
                states, process_rng = [c.cascade_execute("env.last_reset_state")], False
        except Exception as err:  # noqa: BLE001 - an env without the method, whatever the collector raises
            logger.debug("collector envs record no reset state (%s): a resume reseeds them", err)
            return None
        if any(s is None for s in states):
            return None
        return {"workers": states, "process_rng": process_rng}

    def _rewind_collector(self, saved: dict | None) -> bool:
        """Puts the collector's envs (and workers' torch generators) back to the state their
        last reset started from and resets them: the next episodes are the uninterrupted
        run's. Returns ``False`` (nothing done) when ``saved`` does not fit this collector."""
        c = self.collector
        if not saved or not saved.get("workers"):
            return False
        states = saved["workers"]
        multi = _is_multi(c)
        if multi != bool(saved.get("process_rng")) or len(states) != (c.num_workers if multi else 1):
            return False
        if multi:
            c.map_fn("env.rewind_reset", list_of_args=[(s,) for s in states],
                     list_of_kwargs=[{"process_rng": True}] * len(states))
        else:
            c.cascade_execute("env.rewind_reset", states[0], process_rng=False)
        if hasattr(c, "reset"):
            c.reset()
        else:  # TorchRL's RayCollector: each remote collector resets its envs
            c.map_fn("reset")
        return True

    def _eval_rng_state(self) -> dict | None:
        try:
            return env_rng_state(self.eval_env)
        except TypeError:  # a custom env without a known generator: evaluation restarts on resume
            return None

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict` (as read back by
        :func:`~torchrl_hcg.trainers.checkpoint.load_state`): every entry it saves.

        Raises:
            ValueError: the state holds another number of hooks than the trainer has, or a
                state for a hook that cannot load one.
        """
        hook_states = state.get("hooks", [])
        if len(hook_states) != len(self.hooks):
            raise ValueError(f"The checkpoint holds the state of {len(hook_states)} trainer hooks, this trainer has "
                             f"{len(self.hooks)} ({[type(h).__name__ for h in self.hooks]}).")
        for hook, hs in zip(self.hooks, hook_states):
            if hs is not None and not isinstance(hook, StatefulHook):
                raise ValueError(f"The checkpoint holds a state for trainer hook {type(hook).__name__}, which has "
                                 "no load_state_dict.")
        self.loss.load_state_dict(state["loss"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        if state.get("target_updater") is not None:  # checkpoints before it was restored hold {} or nothing
            self.target_updater.load_state_dict(state["target_updater"])
        self.counters = Counters(**state["counters"])
        self._last_losses = state.get("last_losses", {})
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(tuple(state["rng"]["numpy"]))
        py = state["rng"]["python"]
        random.setstate((py[0], tuple(py[1]), py[2]))
        for hook, hs in zip(self.hooks, hook_states):
            if hs is not None:
                hook.load_state_dict(hs)
        if state.get("eval_env_rng") is not None:
            set_env_rng_state(self.eval_env, state["eval_env_rng"])
        # the training envs back to their state at the save (their next episodes are the saved run's)
        self._drop_in_flight()  # collected from the envs' old state: recollected after the rewind
        pending = state.get("pending_batch")
        if pending is not None:
            self._pending_batch = TensorDict(pending["data"], batch_size=pending["batch_size"])
        self._collector_rewound = self._rewind_collector(state.get("collector_envs"))
        if self._collector_rewound:
            self._iter = None

    def save_checkpoint(self, path: str | Path) -> Path:
        """Writes a new checkpoint generation of the trainer state and the replay buffer's
        filled rows under the run folder ``path`` (or its ``checkpoint`` pointer) and
        returns it. Crash-safe: the generation is complete and synced before the pointer
        ``path/checkpoint`` switches to it; the previous good generation is kept (see
        :mod:`torchrl_hcg.trainers.checkpoint`). Refuses to write non-finite weights.
        """
        path = Path(path)
        run_dir = path.parent if path.name in ("checkpoint", "checkpoints") else path
        bad = non_finite_tensors(self.loss.state_dict())
        if bad:
            raise NonFiniteError(
                f"Non-finite parameters {bad[:5]} at epoch {self.counters.epoch}: no checkpoint written, "
                "the last one is kept."
            )

        def write(gen: Path) -> None:
            save_state(self.state_dict(), gen / "trainer.pt")
            dump_replay_buffer(self.replay_buffer, gen / "replay_buffer")

        info = {"epoch": self.counters.epoch, "env_steps": self.counters.env_steps, "episodes": self.counters.episodes}
        gen = CheckpointDir(run_dir).save(write, info, keep=getattr(self, "_checkpoint_generation", None))
        self._checkpoint_generation = gen
        logger.info("checkpoint %s written (epoch %d)", gen, self.counters.epoch)
        return gen

    def load_checkpoint(self, path: str | Path) -> None:
        """Restores the trainer and its replay buffer from the run folder ``path`` (or its
        ``checkpoint`` pointer, or one generation folder). The pointer's generation is
        checked against its manifest (sizes, checksums) and for finite weights; a damaged
        one is skipped with a warning for the newest older one that passes. Only JSON,
        memmaps and ``weights_only`` tensors are read: no code runs from the files.

        Raises:
            FileNotFoundError: no checkpoint.
            ~torchrl_hcg.trainers.checkpoint.CheckpointError: every generation is damaged, or
                the checkpoint is of the old pickle format.
        """
        path = Path(path)
        states: dict[Path, dict] = {}

        def check(gen: Path) -> None:
            state = load_state(gen / "trainer.pt")
            if not isinstance(state, dict) or "loss" not in state or "counters" not in state:
                raise CorruptCheckpointError(f"{gen / 'trainer.pt'} is not a trainer state")
            bad = non_finite_tensors(state["loss"])
            if bad:
                raise CorruptCheckpointError(f"{gen / 'trainer.pt'} holds non-finite weights {bad[:5]}")
            load_replay_buffer(self.replay_buffer, gen / "replay_buffer")  # fully rewritten by a fallback
            states[gen] = state

        if (path / "MANIFEST.json").exists() and not path.is_symlink():  # one generation, as named
            verify_generation(path)
            check(path)
            gen = path
        else:
            run_dir = path.parent if path.name in ("checkpoint", "checkpoints") else path
            gen, _ = CheckpointDir(run_dir).find(check)
        self.load_state_dict(states[gen])
        self._checkpoint_generation = gen
        if self._collector_rewound:
            logger.info("training envs put back to their state at the checkpoint (an exact resume)")
        elif self.seed is not None and hasattr(self.collector, "set_seed"):
            new_seed = resume_seed(self.seed, self.counters.episodes)
            self.collector.set_seed(new_seed)
            if hasattr(self.collector, "reset"):
                self.collector.reset()  # the next episodes start from resets under the new seed
            self._iter = None
            logger.info("training envs reseeded with %d (seed %d, %d episodes so far)", new_seed, self.seed,
                        self.counters.episodes)
        logger.info("resumed from %s at epoch %d, %d env steps", gen, self.counters.epoch, self.counters.env_steps)
