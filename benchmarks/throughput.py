"""Throughput benchmark of torchrl-hcg against plain references, measured in one run.

Ratios (ours / reference), each with a goal (issue 21):

(a) collector     env steps/s of the trainer's TorchRL collector (exploring policy) over a
                  raw gymnasium loop that calls the same actor network per step.   goal >= 0.9
                  A second row: a trainer with env.envs_per_worker=4 (one batched env, one
                  policy call per step for 4 envs) over the same one-env raw loop.
(b) update        gradient steps/s of ``trainer.update()`` at batch 256 (buffer sampling + HER
                  relabel + loss + backward + Adam) over a minimal plain-PyTorch fp32 DDPG
                  update, per update mode: fp32 (the recipe's exact default), fp32-fast
                  (fused Adam + block sampling), bf16 (autocast matmuls).  goal >= 1.0 fp32,
                  >= 1.8 bf16 (only where the CPU has native bf16)
(c) train loop    env steps/s of collect()+update() cycles over Stable-Baselines3
                  DDPG + HerReplayBuffer with matched settings.                    goal >= 2
                  One row per --c-collection: sync (the exact loop, one core, as SB3) and
                  overlap (env.collection=overlap: an env worker process collects the next
                  cycle while the learner trains, so two cores).
(d) samples/s     of the update at batch 256 and 5120, fp32-fast and bf16, over the plain
                  fp32 update at the same batch.                goal >= 1.0 fp32, >= 1.8 bf16
(e) paper loop    env steps/s of collect()+update() at the paper's scale in one process (40
                  episodes, then 40 updates of batch 5120 per cycle): bf16 over fp32 (info)

The machine may be shared: every measurement is repeated and the ours/reference
measurements alternate inside each repeat; the printed numbers are medians. This is a
benchmark, not a test: nothing here asserts on timings.

Usage::

    .venv/bin/python benchmarks/throughput.py            # full (a few minutes)
    .venv/bin/python benchmarks/throughput.py --quick    # smoke mode (< 60 s)
    .venv/bin/python benchmarks/throughput.py --json bench.json
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # torchrl's storage-init INFO lines

import numpy as np
import torch
from torch import nn

# run from a checkout without installing the package
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_hcg.utils import provenance  # noqa: E402

GOALS = {"collector": 0.9, "train_loop": 2.0}
MODE_GOALS = {"fp32": 1.0, "fp32-fast": 1.0, "fp32-compile": 1.0, "bf16": 1.8, "bf16-compile": 1.8}

#: update modes: the trainer's ``optim`` config fields (see torchrl_hcg/trainers/config.py)
MODES: dict[str, dict] = {
    "fp32": {},  # the recipe's default: exact fp32, single-tensor Adam, one sample call per batch
    "fp32-fast": {"fused": True, "sample_block": True},
    "bf16": {"precision": "bf16", "sample_block": True},  # fused: auto -> fused Adam
    "fp32-compile": {"fused": True, "sample_block": True, "compile": True},
    "bf16-compile": {"precision": "bf16", "sample_block": True, "compile": True},
}


@dataclass
class Sizes:
    repeats: int
    a_steps: int  # env steps per (a) measurement
    b_updates: int  # updates_per_cycle of the (b) trainer; one update() call per measurement
    b_calls: int  # update() calls per (b) measurement
    b_prefill_episodes: int
    c_steps: int  # env steps per (c) measurement (a multiple of 2*T)
    c_warm_episodes: int  # untimed warm-up (also SB3's learning_starts, in episodes)
    d_updates: int = 4  # updates_per_cycle of the batch-5120 (d) trainers; one update() call per measurement
    e_episodes: int = 40  # (e) episodes per cycle
    e_updates: int = 40  # (e) updates of batch 5120 per cycle
    e_cycles: int = 1  # (e) cycles per measurement


FULL = Sizes(repeats=3, a_steps=1000, b_updates=40, b_calls=1, b_prefill_episodes=20, c_steps=2000, c_warm_episodes=6,
             d_updates=4)
QUICK = Sizes(repeats=2, a_steps=300, b_updates=40, b_calls=1, b_prefill_episodes=6, c_steps=400, c_warm_episodes=4,
              d_updates=2, e_episodes=4, e_updates=4)


# ---------------------------------------------------------------------- machine / versions
def machine_info(threads: int) -> dict[str, Any]:
    """The CPU (model, kernel-deciding flags, cores), torch threads, load and Python version
    (:func:`torchrl_hcg.utils.provenance.machine_info`, flattened for this report)."""
    info = provenance.machine_info(threads)
    cpu = info.pop("cpu")
    return {"cpu": cpu["model"], "isa": cpu["isa"], "cores": cpu["cores"], "usable_cores": cpu["usable_cores"], **info}


def versions() -> dict[str, str]:
    out = {}
    for name in (
        "torch", "torchrl", "tensordict", "gymnasium", "gymnasium_robotics", "mujoco", "numpy", "stable_baselines3"
    ):
        try:
            mod = __import__(name)
            out[name] = getattr(mod, "__version__", "?")
        except Exception:  # noqa: BLE001 - a missing package is reported, not fatal
            out[name] = "not installed"
    return out


# ---------------------------------------------------------------------- helpers
def timed(fn: Callable[[], float]) -> float:
    """Runs ``fn`` (which returns a count) and returns count / seconds."""
    t0 = time.perf_counter()
    count = fn()
    return count / (time.perf_counter() - t0)


def trainer_config(env_id: str, *, updates: int, replay_size: int = 1_000_000, batch: int = 256,
                   episodes: int = 2, optim: dict | None = None) -> dict:
    return {
        "seed": 0,
        "device": "cpu",
        "env": {"name": env_id, "num_workers": 1},
        "replay": {"kind": "her", "strategy": "future", "replay_k": 4, "size": replay_size},
        "model": {"hidden": [256, 256, 256]},
        "optim": dict(optim or {}),
        "trainer": {
            "episodes_per_cycle": episodes,
            "updates_per_cycle": updates,
            "batch_size": batch,
            "test_episodes": 1,
            "checkpoint_every": 0,
        },
    }


# ---------------------------------------------------------------------- (a) collector
class CollectorBench:
    """Ours: iterate the trainer's collector. Reference: raw gymnasium + the same actor."""

    def __init__(self, env_id: str, steps: int, batched: tuple[int, ...] = (4,)) -> None:
        import gymnasium
        import gymnasium_robotics

        from torchrl_hcg.trainers import build_trainer

        gymnasium.register_envs(gymnasium_robotics)
        self.trainer = build_trainer(trainer_config(env_id, updates=0, replay_size=10_000))
        self.T = self.trainer.horizon
        self.per_batch = self.trainer.config.episodes_per_cycle * self.T
        self.n_batches = max(1, round(steps / self.per_batch))
        self.iter = iter(self.trainer.collector)
        # env.envs_per_worker=n: one worker stepping n envs, the policy called once per step for all
        self.batched: dict[int, Any] = {}
        for n in batched:
            cfg = trainer_config(env_id, updates=0, replay_size=10_000, episodes=n)
            cfg["env"]["envs_per_worker"] = n
            tr = build_trainer(cfg)
            it = iter(tr.collector)
            next(it)  # warm-up
            self.batched[n] = (tr, it, max(1, round(steps / (n * self.T))))
        self.net = self.trainer.policy.module  # GoalActorNet: forward(observation, desired_goal, achieved_goal)
        expl = self.trainer.collector.policy
        expl = getattr(expl, "policy", expl)  # builder._DirectPolicy wraps the behaviour policy
        expl = [m for m in getattr(expl, "module", [expl]) if hasattr(m, "noise_eps")]
        self.noise_eps = expl[0].noise_eps if expl else 0.2
        self.random_eps = expl[0].random_eps if expl else 0.3
        self.max_action = float(getattr(self.net, "max_action", 1.0))
        self.env = gymnasium.make(env_id)
        self.obs, _ = self.env.reset(seed=0)
        next(self.iter)  # warm-up (first reset, lazy init)
        self.raw(self.T)
        # counters for the extra info line (trainer.collect, with buffer extend + normaliser)
        self._collect_trainer = None

    def ours(self) -> float:
        def run() -> int:
            n = 0
            for _ in range(self.n_batches):
                n += next(self.iter).numel()
            return n

        return timed(run)

    def ours_batched(self, n: int) -> Callable[[], float]:
        """The collector of a trainer with ``env.envs_per_worker=n`` (``episodes_per_cycle=n``)."""

        def measure() -> float:
            _, it, batches = self.batched[n]

            def run() -> int:
                return sum(next(it).numel() for _ in range(batches))

            return timed(run)

        return measure

    def raw(self, steps: int | None = None) -> float:
        steps = steps or self.n_batches * self.per_batch
        env, net, T, m = self.env, self.net, self.T, self.max_action

        def run() -> int:
            obs = self.obs
            for i in range(steps):
                with torch.no_grad():
                    o = torch.as_tensor(obs["observation"], dtype=torch.float32).unsqueeze(0)
                    dg = torch.as_tensor(obs["desired_goal"], dtype=torch.float32).unsqueeze(0)
                    ag = torch.as_tensor(obs["achieved_goal"], dtype=torch.float32).unsqueeze(0)
                    a = net(o, dg, ag)
                    # the same exploration as GaussianEpsilonExploration
                    a = (a + self.noise_eps * m * torch.randn(a.shape)).clamp(-m, m)
                    if torch.rand(()) < self.random_eps:
                        a = (torch.rand(a.shape) * 2 - 1) * m
                obs, _, _, _, _ = env.step(a.squeeze(0).numpy())
                if (i + 1) % T == 0:
                    obs, _ = env.reset()
            self.obs = obs
            return steps

        return timed(run)

    def collect(self) -> float:
        """trainer.collect() (collector + buffer extend + normaliser update), info only."""
        tr = self.trainer

        def run() -> int:
            s0 = tr.counters.env_steps
            for _ in range(self.n_batches):
                tr.collect()
            return tr.counters.env_steps - s0

        # collect() keeps its own iterator over the collector; share ours so that both
        # stay aligned to episode boundaries
        tr._iter = self.iter
        return timed(run)


# ---------------------------------------------------------------------- (b) update
class PlainDDPG:
    """Minimal plain-PyTorch DDPG update: nn.Sequential MLPs, a random pre-made batch."""

    def __init__(self, in_dim: int, action_dim: int, hidden=(256, 256, 256), batch: int = 256, gamma: float = 0.98,
                 polyak: float = 0.95, updates_per_target: int = 40, bf16: bool = False) -> None:
        def mlp(i: int, o: int) -> nn.Sequential:
            layers, d = [], i
            for h in hidden:
                layers += [nn.Linear(d, h), nn.ReLU()]
                d = h
            layers.append(nn.Linear(d, o))
            return nn.Sequential(*layers)

        g = torch.Generator().manual_seed(0)
        self.actor = mlp(in_dim, action_dim)
        self.critic = mlp(in_dim + action_dim, 1)
        self.actor_t = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_t = copy.deepcopy(self.critic).requires_grad_(False)
        adam = {"fused": True} if bf16 else {}  # the fp32 reference keeps PyTorch's default Adam
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-3, **adam)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=1e-3, **adam)
        self.bf16 = bf16
        self.s = torch.randn(batch, in_dim, generator=g)
        self.a = torch.rand(batch, action_dim, generator=g) * 2 - 1
        self.r = -(torch.rand(batch, 1, generator=g) < 0.5).float()
        self.s2 = torch.randn(batch, in_dim, generator=g)
        self.gamma, self.polyak, self.k = gamma, polyak, updates_per_target
        self.clip = -1.0 / (1.0 - gamma)

    def step(self) -> None:
        if self.bf16:
            return self._step_bf16()
        with torch.no_grad():
            q2 = self.critic_t(torch.cat([self.s2, torch.tanh(self.actor_t(self.s2))], -1))
            y = (self.r + self.gamma * q2).clamp(self.clip, 0.0)
        q = self.critic(torch.cat([self.s, self.a], -1))
        critic_loss = (q - y).pow(2).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        pi = torch.tanh(self.actor(self.s))
        actor_loss = -self.critic(torch.cat([self.s, pi], -1)).mean() + pi.pow(2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

    def _step_bf16(self) -> None:
        """The same update with bf16-autocast network calls, fp32 losses, one backward and fused Adam."""
        with torch.autocast("cpu", dtype=torch.bfloat16):
            with torch.no_grad():
                q2 = self.critic_t(torch.cat([self.s2, torch.tanh(self.actor_t(self.s2))], -1)).float()
            y = (self.r + self.gamma * q2).clamp(self.clip, 0.0)
            q = self.critic(torch.cat([self.s, self.a], -1)).float()
            pi = torch.tanh(self.actor(self.s))
            self.critic.requires_grad_(False)
            actor_q = self.critic(torch.cat([self.s, pi], -1)).float()
            self.critic.requires_grad_(True)
        loss = (q - y).pow(2).mean() - actor_q.mean() + pi.float().pow(2).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.actor_opt.step()

    @torch.no_grad()
    def target_update(self) -> None:
        for net, tgt in ((self.actor, self.actor_t), (self.critic, self.critic_t)):
            for p, pt in zip(net.parameters(), tgt.parameters()):
                pt.lerp_(p, 1.0 - self.polyak)

    def run(self, n: int) -> int:
        for i in range(n):
            self.step()
            if (i + 1) % self.k == 0:
                self.target_update()
        return n


class UpdateBench:
    """Ours: ``trainer.update()`` of one trainer per update mode, all on the same pre-filled
    episodes and normaliser statistics. Reference: :class:`PlainDDPG` fp32 at the same batch
    (and, for information, plain bf16 + fused Adam: the machine's bf16 ceiling)."""

    def __init__(self, env_id: str, sizes: Sizes, *, batch: int, updates: int, calls: int, modes: list[str],
                 plain_bf16: bool) -> None:
        from torchrl_hcg.trainers import build_trainer

        self.trainers: dict[str, Any] = {}
        episodes, norm_state = [], None
        for mode in modes:
            cfg = trainer_config(env_id, updates=updates, replay_size=200_000, batch=batch, optim=MODES[mode])
            tr = build_trainer(cfg)
            if not episodes:
                for _ in range(max(1, sizes.b_prefill_episodes // tr.config.episodes_per_cycle)):
                    episodes.append(tr.collect())
                norm_state = tr.normalizer.state_dict()
            else:
                for eps in episodes:
                    tr.replay_buffer.extend(eps)
                tr.normalizer.load_state_dict(norm_state)
            t0 = time.perf_counter()
            tr.update()  # warm-up (and, for compile modes, the compilation)
            if "compile" in mode:
                tr.update()
                print(f"  {mode} at batch {batch}: warm-up incl. compilation {time.perf_counter() - t0:.1f} s",
                      flush=True)
            self.trainers[mode] = tr
        self.calls = calls
        self.batch = batch
        action_dim = tr.collector.env.action_spec.shape[-1]
        feat = tr.normalizer.feature_dim
        self.plain = PlainDDPG(feat, action_dim, batch=batch, updates_per_target=updates)
        self.plain_bf16 = PlainDDPG(feat, action_dim, batch=batch, updates_per_target=updates, bf16=True) \
            if plain_bf16 else None
        self.n = updates
        self.plain.run(self.n)
        if self.plain_bf16 is not None:
            self.plain_bf16.run(self.n)

    def ours(self, mode: str) -> Callable[[], float]:
        tr = self.trainers[mode]

        def measure() -> float:
            def run() -> int:
                g0 = tr.counters.grad_steps
                for _ in range(self.calls):
                    tr.update()
                return tr.counters.grad_steps - g0

            return timed(run)

        return measure

    def ref(self) -> float:
        return timed(lambda: self.plain.run(self.n * self.calls))

    def ref_bf16(self) -> float:
        return timed(lambda: self.plain_bf16.run(self.n * self.calls))


# ---------------------------------------------------------------------- (e) paper-scale loop
class PaperLoopBench:
    """collect()+update() cycles at the paper's scale in one process: 40 episodes, then 40
    updates of batch 5120 (20 MPI workers x 2 rollouts, each averaging batch 256), per mode."""

    def __init__(self, env_id: str, sizes: Sizes, modes: list[str]) -> None:
        from torchrl_hcg.trainers import build_trainer

        self.trainers = {}
        for mode in modes:
            cfg = trainer_config(env_id, updates=sizes.e_updates, batch=5120, episodes=sizes.e_episodes,
                                 optim=MODES[mode])
            tr = build_trainer(cfg)
            tr.collect()  # untimed warm-up cycle
            tr.update()
            self.trainers[mode] = tr
        self.cycles = sizes.e_cycles

    def ours(self, mode: str) -> Callable[[], float]:
        tr = self.trainers[mode]

        def measure() -> float:
            def run() -> int:
                s0 = tr.counters.env_steps
                for _ in range(self.cycles):
                    tr.collect()
                    tr.update()
                return tr.counters.env_steps - s0

            return timed(run)

        return measure


# ---------------------------------------------------------------------- (c) training loop
class LoopBench:
    """Ours: collect()+update() cycles (2 episodes, 40 updates), one trainer per ``collections``
    entry. Reference: SB3 DDPG + HER.

    ``sync`` is the exact loop (collect, then train, in one process). ``overlap`` is
    ``env.collection=overlap``: one env worker process collects the next cycle's episodes
    while this process runs the 40 updates (weights one cycle behind), so it uses a second
    core where SB3 and ``sync`` use one."""

    def __init__(self, env_id: str, sizes: Sizes, threads: int, optim: dict | None = None,
                 collections: tuple[str, ...] = ("sync",), envs: int = 1) -> None:
        from torchrl_hcg.trainers import build_trainer

        if envs not in (1, 2):
            raise ValueError(f"--c-envs must be 1 or 2 (the cycle's 2 episodes), got {envs}")
        self.envs = envs
        self.trainers = {}
        for collection in collections:
            cfg = trainer_config(env_id, updates=40, optim=optim)
            cfg["env"]["collection"] = collection
            cfg["env"]["envs_per_worker"] = envs  # 2: the cycle's 2 episodes side by side in one batched env
            self.trainers[collection] = build_trainer(cfg)
        first = next(iter(self.trainers.values()))
        self.T = first.horizon
        per_cycle = first.config.episodes_per_cycle * self.T
        self.cycles = max(1, round(sizes.c_steps / per_cycle))
        self.steps = self.cycles * per_cycle
        for tr in self.trainers.values():
            for _ in range(max(1, sizes.c_warm_episodes // tr.config.episodes_per_cycle)):
                self._cycle(tr)
        self.sb3 = self._make_sb3(env_id, sizes, threads)
        # work done in the timed part only: (env steps, gradient steps) of each of ours and of SB3
        self.work = {**{c: [0, 0] for c in self.trainers}, "sb3": [0, 0]}

    @staticmethod
    def _cycle(tr: Any) -> None:
        tr.collect()  # overlap: waits for the episodes collected during the last update()
        if tr.collection == "overlap":
            tr.collect_ahead()  # the worker collects the next cycle's episodes ...
        tr.update()  # ... while this process trains

    def ours(self, collection: str) -> Callable[[], float]:
        tr = self.trainers[collection]

        def measure() -> float:
            def run() -> int:
                s0, g0 = tr.counters.env_steps, tr.counters.grad_steps
                for _ in range(self.cycles):
                    self._cycle(tr)
                self.work[collection][0] += tr.counters.env_steps - s0
                self.work[collection][1] += tr.counters.grad_steps - g0
                return tr.counters.env_steps - s0

            return timed(run)

        return measure

    @staticmethod
    def key(collection: str) -> str:
        """The summary key of a (c) row: ``train_loop`` for sync (as before the rows), else
        ``train_loop_<collection>``."""
        return "train_loop" if collection == "sync" else f"train_loop_{collection}"

    def close(self) -> None:
        for tr in self.trainers.values():
            tr._drop_in_flight()  # an overlapped batch still in flight (a no-op otherwise)
            tr.collector.shutdown()

    def _make_sb3(self, env_id: str, sizes: Sizes, threads: int):
        import gymnasium
        import gymnasium_robotics
        from stable_baselines3 import DDPG, HerReplayBuffer
        from stable_baselines3.common.noise import NormalActionNoise

        gymnasium.register_envs(gymnasium_robotics)
        if self.envs == 1:
            env = gymnasium.make(env_id)
        else:  # the cycle's 2 episodes side by side, one policy call per step for both (as ours)
            from stable_baselines3.common.env_util import make_vec_env

            env = make_vec_env(env_id, n_envs=self.envs, seed=0)
        n_act = env.action_space.shape[-1]
        model = DDPG(
            "MultiInputPolicy",
            env,
            learning_rate=1e-3,
            buffer_size=1_000_000,
            learning_starts=sizes.c_warm_episodes * self.T - 1,  # trains from the last warm-up rollout on
            batch_size=256,
            tau=0.05,
            gamma=1.0 - 1.0 / self.T,
            # 2 episodes a training round: with n envs SB3 trains every k vectorised steps (k * n env
            # steps) and refuses an episode count, so k = 2T / n
            train_freq=(2, "episode") if self.envs == 1 else (2 * self.T // self.envs, "step"),
            gradient_steps=40,
            action_noise=NormalActionNoise(np.zeros(n_act), 0.2 * np.ones(n_act)),
            replay_buffer_class=HerReplayBuffer,
            replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
            policy_kwargs=dict(net_arch=[256, 256, 256]),
            seed=0,
            device="cpu",
            verbose=0,
        )
        torch.set_num_threads(threads)  # SB3 must not change it; set again to be sure
        model.learn(total_timesteps=sizes.c_warm_episodes * self.T)  # untimed warm-up
        return model

    def ref(self) -> float:
        model = self.sb3

        def run() -> int:
            n0, g0 = model.num_timesteps, model._n_updates
            model.learn(total_timesteps=self.steps, reset_num_timesteps=False)
            self.work["sb3"][0] += model.num_timesteps - n0
            self.work["sb3"][1] += model._n_updates - g0
            return model.num_timesteps - n0

        return timed(run)


# ---------------------------------------------------------------------- Q error of bf16
@torch.no_grad()
def q_error(trainer: Any, n: int = 1024) -> dict[str, float]:
    """Q(s, a) and the clipped target of ``n`` transitions sampled from ``trainer``'s buffer,
    in bf16 against fp32 (the same networks, the loss's :meth:`set_precision`)."""
    loss = trainer.loss
    batch = trainer.replay_buffer.sample(n)
    old = loss.matmul_dtype
    out = {}
    for dtype in (torch.float32, torch.bfloat16):
        loss.set_precision(dtype)
        out[dtype] = (loss.call_net("value", batch).squeeze(-1), loss.value_target(batch)[0])
    loss.set_precision(old)
    (q32, y32), (q16, y16) = out[torch.float32], out[torch.bfloat16]
    dq, dy = (q16 - q32).abs(), (y16 - y32).abs()
    return {"q_mean": q32.mean().item(), "q_std": q32.std().item(), "dq_max": dq.max().item(),
            "dq_mean": dq.mean().item(), "dq_rel_mean": (dq.mean() / q32.abs().mean().clamp_min(1e-12)).item(),
            "dtarget_max": dy.max().item(), "dtarget_mean": dy.mean().item()}


# ---------------------------------------------------------------------- main
def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


@dataclass
class Group:
    """A reference and its candidates. Every repeat measures each candidate right next to
    its own reference measurement (which goes first alternates), so a ratio is taken over
    two adjacent measurements: on a shared machine the load drifts less within a pair than
    across a repeat."""

    ref: Callable[[], float]
    cands: dict[str, Callable[[], float]]
    repeats: int


def main(argv: list[str] | None = None) -> int:
    from torchrl_hcg.objectives.hcg import native_bf16

    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", default="FetchReach-v4", help="goal env id (default FetchReach-v4)")
    p.add_argument("--quick", action="store_true", help="short smoke mode (< 90 s)")
    p.add_argument("--json", metavar="PATH", help="also write the numbers to PATH")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads of the measured process (default 1)")
    p.add_argument("--repeats", type=int, default=None,
                   help="override the number of repeats ((b) and (d) use 3x as many short ones)")
    p.add_argument("--only", default="abcde", help="subset of the ratios to run, e.g. 'bd' (default abcde)")
    p.add_argument("--compile", action="store_true",
                   help="also measure the torch.compile modes in (b) (compilation takes about a minute each)")
    p.add_argument("--bf16", choices=("auto", "on", "off"), default="auto",
                   help="measure the bf16 modes: auto = only on a CPU with native bf16 (default)")
    p.add_argument("--c-mode", choices=sorted(MODES), default="fp32", help="update mode of ours in (c) (default fp32)")
    p.add_argument("--c-envs", type=int, choices=(1, 2), default=1,
                   help="envs stepped side by side in (c), for ours (env.envs_per_worker) and SB3 (a DummyVecEnv): "
                        "1 (default) or 2, the cycle's 2 episodes at once as baselines' rollout_batch_size 2")
    p.add_argument("--c-collection", nargs="+", choices=("sync", "overlap"), default=["sync", "overlap"],
                   help="env.collection of ours in (c), one row each (default: sync overlap; overlap collects "
                        "in a second process, i.e. on a second core)")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    sizes = copy.copy(QUICK if args.quick else FULL)
    if args.repeats:
        sizes.repeats = args.repeats
    t_start = time.perf_counter()

    info = machine_info(args.threads)
    vers = versions()
    native = native_bf16()
    bf16 = args.bf16 == "on" or (args.bf16 == "auto" and native)
    info["native_bf16"] = native
    print(f"machine: {info['cpu']} ({', '.join(info['isa']) or 'no avx2'}), {info['cores']} cores "
          f"({info['usable_cores']} usable), torch threads {info['torch_threads']}, loadavg {info['loadavg']}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in vers.items()) + f", python {info['python']}")
    print(f"env {args.env}, mode {'quick' if args.quick else 'full'}, {sizes.repeats} repeats, medians reported; "
          f"native bf16: {native}, bf16 modes {'measured' if bf16 else 'skipped'}")

    sb3_ok = True
    if "c" in args.only:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            sb3_ok = False
            print("SKIP (c): stable-baselines3 is not importable; install it with "
                  "`.venv/bin/pip install \"stable-baselines3>=2.3\"` (the project's `bench` extra).")

    modes = ["fp32", "fp32-fast"] + (["bf16"] if bf16 else [])
    if args.compile:
        modes += ["fp32-compile"] + (["bf16-compile"] if bf16 else [])
    groups: dict[str, Group] = {}
    extra: dict[str, Callable[[], float]] = {}
    t0 = time.perf_counter()
    if "a" in args.only:
        a = CollectorBench(args.env, sizes.a_steps)
        groups["collector"] = Group(a.raw, {"ours": a.ours, **{f"ours_x{n}": a.ours_batched(n) for n in a.batched}},
                                    sizes.repeats)
        extra["trainer.collect() env steps/s (collector + buffer extend + normaliser)"] = a.collect
    b256 = b5120 = None
    if "b" in args.only or "d" in args.only:
        b256 = UpdateBench(args.env, sizes, batch=256, updates=sizes.b_updates, calls=sizes.b_calls, modes=modes,
                           plain_bf16=bf16)
        groups["update_256"] = Group(b256.ref, {m: b256.ours(m) for m in modes}, 3 * sizes.repeats)
        if bf16:
            groups["update_256"].cands["plain-bf16"] = b256.ref_bf16
    if "d" in args.only:
        m5120 = ["fp32", "fp32-fast"] + (["bf16"] if bf16 else [])
        b5120 = UpdateBench(args.env, sizes, batch=5120, updates=sizes.d_updates, calls=1, modes=m5120,
                            plain_bf16=bf16)
        groups["update_5120"] = Group(b5120.ref, {m: b5120.ours(m) for m in m5120}, 3 * sizes.repeats)
        if bf16:
            groups["update_5120"].cands["plain-bf16"] = b5120.ref_bf16
    if "c" in args.only and sb3_ok:
        c = LoopBench(args.env, sizes, args.threads, optim=MODES[args.c_mode],
                      collections=tuple(dict.fromkeys(args.c_collection)), envs=args.c_envs)
        groups["train_loop"] = Group(c.ref, {col: c.ours(col) for col in c.trainers}, sizes.repeats)
    if "e" in args.only:
        e = PaperLoopBench(args.env, sizes, ["fp32"] + (["bf16"] if bf16 else []))
        loops = {m: e.ours(m) for m in e.trainers}
        groups["paper_loop"] = Group(loops.pop("fp32"), loops, sizes.repeats)
    torch.set_num_threads(args.threads)
    print(f"setup {time.perf_counter() - t0:.1f} s")

    results: dict[str, dict[str, list[float]]] = {g: {"ref": [], **{k: [] for k in v.cands}} for g, v in groups.items()}
    pairs: dict[str, dict[str, list[float]]] = {g: {k: [] for k in v.cands} for g, v in groups.items()}
    extras: dict[str, list[float]] = {k: [] for k in extra}
    for name, group in groups.items():
        for r in range(group.repeats):
            if not group.cands:  # (e) without bf16: the fp32 loop alone
                results[name]["ref"].append(group.ref())
            for j, (cand, fn) in enumerate(group.cands.items()):
                if (r + j) % 2:
                    ref_v = group.ref()
                    cand_v = fn()
                else:
                    cand_v = fn()
                    ref_v = group.ref()
                results[name]["ref"].append(ref_v)
                results[name][cand].append(cand_v)
                pairs[name][cand].append(cand_v / ref_v)
            if name == "collector":
                for ename, efn in extra.items():
                    extras[ename].append(efn())
            print(f"  {name} repeat {r + 1}/{group.repeats}: ref={results[name]['ref'][-1]:.1f} " + " ".join(
                f"{k}={v[-1]:.1f}" for k, v in results[name].items() if k != "ref"), flush=True)

    print()
    print(f"{'name':<52} {'ours':>10} {'reference':>10} {'ratio':>7} {'goal':>7}  result   (reference = ...)")
    summary: dict[str, Any] = {}

    def row(key: str, label: str, ours: list[float], ref: list[float] | None, goal: float | None, ref_label: str,
            scale: float = 1.0, ratios: list[float] | None = None) -> None:
        """ours and reference: medians over their measurements; ratio: the median over the
        adjacent (candidate, reference) pairs."""
        ours_m = median(ours) * scale
        ref_m = median(ref) * scale if ref else float("nan")
        ratio = median(ratios) if ratios else float("nan")
        verdict = "info" if goal is None or not ref else ("PASS" if ratio >= goal else "FAIL")
        goal_s = "-" if goal is None else f">= {goal}"
        ratio_s = f"{ratio:>7.2f}" if ref else f"{'-':>7}"
        ref_s = f"{ref_m:>10.1f}" if ref else f"{'-':>10}"
        print(f"{label:<52} {ours_m:>10.1f} {ref_s} {ratio_s} {goal_s:>7}  {verdict:<7}  ({ref_label})")
        summary[key] = {
            "ours": ours_m, "reference": ref_m if ref else None, "ratio": ratio if ref else None, "goal": goal,
            "pass": (ratio >= goal) if (goal is not None and ref) else None,
            "ours_runs": [x * scale for x in ours], "reference_runs": [x * scale for x in ref] if ref else None,
            "ratio_runs": ratios,
        }

    if "collector" in results:
        v = results["collector"]
        row("collector", "(a) collector env steps/s", v["ours"], v["ref"], GOALS["collector"],
            "raw gymnasium + same actor", ratios=pairs["collector"]["ours"])
        for cand in [k for k in v if k.startswith("ours_x")]:
            row(f"collector_{cand[5:]}", f"(a) collector, env.envs_per_worker={cand[6:]}", v[cand], v["ref"],
                GOALS["collector"], "raw gymnasium + same actor, one env", ratios=pairs["collector"][cand])
    if "update_256" in results and "b" in args.only:
        v = results["update_256"]
        for m in modes:
            row(f"update_{m}", f"(b) gradient steps/s, batch 256, {m}", v[m], v["ref"], MODE_GOALS[m],
                "plain PyTorch fp32 DDPG update", ratios=pairs["update_256"][m])
        if "plain-bf16" in v:
            row("update_plain_bf16", "(b) info: plain PyTorch bf16, batch 256", v["plain-bf16"], v["ref"], None,
                "plain PyTorch fp32", ratios=pairs["update_256"]["plain-bf16"])
    if "d" in args.only:
        for batch, key in ((256, "update_256"), (5120, "update_5120")):
            v = results[key]
            for m in [k for k in v if k not in ("ref", "plain-bf16") and "compile" not in k]:
                row(f"samples_{batch}_{m}", f"(d) samples/s of the update, batch {batch}, {m}", v[m], v["ref"],
                    MODE_GOALS[m], f"plain PyTorch fp32, batch {batch}", scale=batch, ratios=pairs[key][m])
            if "plain-bf16" in v:
                row(f"samples_{batch}_plain_bf16", f"(d) info: plain PyTorch bf16, batch {batch}", v["plain-bf16"],
                    v["ref"], None, "plain PyTorch fp32", scale=batch, ratios=pairs[key]["plain-bf16"])
    if "train_loop" in results:
        v = results["train_loop"]
        for col in c.trainers:
            cores = "1 core" if col == "sync" else "2 cores"
            envs = "" if c.envs == 1 else f", {c.envs} envs"
            row(c.key(col), f"(c) train loop env steps/s, {args.c_mode} {col} ({cores}{envs})", v[col], v["ref"],
                GOALS["train_loop"], f"SB3 DDPG + HerReplayBuffer, 1 core{envs}", ratios=pairs["train_loop"][col])
    if "paper_loop" in results:
        v = results["paper_loop"]
        row("paper_loop_fp32", "(e) paper-scale loop env steps/s, fp32", v["ref"], None, None,
            f"{sizes.e_episodes} episodes + {sizes.e_updates} updates of batch 5120 per cycle")
        if "bf16" in v:
            row("paper_loop_bf16", "(e) paper-scale loop env steps/s, bf16", v["bf16"], v["ref"], None,
                "the same loop in fp32", ratios=pairs["paper_loop"]["bf16"])
    for name, xs in extras.items():
        print(f"info: {name}: {median(xs):.1f}")
    if "train_loop" in groups:
        # sanity check that both loops did the same work: 40 gradient steps per 100 env steps
        work = {k: g / e for k, (e, g) in c.work.items()}
        print("info: (c) gradient steps per env step in the timed part: " + ", ".join(
            f"{k} {v:.3f}" for k, v in work.items()) + f"; torch threads at the end {torch.get_num_threads()}")
        for col in c.trainers:
            if c.key(col) in summary:
                summary[c.key(col)]["grad_steps_per_env_step"] = {"ours": work[col], "sb3": work["sb3"]}
        c.close()
    if b256 is not None:
        err = q_error(b256.trainers["fp32"])
        summary["q_error_bf16"] = err
        print(f"info: bf16 against fp32 on 1024 sampled transitions (fp32 trainer after the (b) updates; Q mean "
              f"{err['q_mean']:.3f}, std {err['q_std']:.3f}): |dQ| max {err['dq_max']:.4f}, mean {err['dq_mean']:.4f} "
              f"({100 * err['dq_rel_mean']:.2f} % of |Q|); |d target| max {err['dtarget_max']:.4f}, "
              f"mean {err['dtarget_mean']:.4f}")
    if "c" in args.only and not sb3_ok:
        print("(c) train loop env steps/s: SKIPPED (stable-baselines3 not installed)")
    elapsed = time.perf_counter() - t_start
    info["loadavg_end"] = provenance.load_average()
    print(f"total {elapsed:.1f} s, loadavg at the end {info['loadavg_end']}")

    if args.json:
        out = {
            "env": args.env, "mode": "quick" if args.quick else "full", "sizes": vars(sizes),
            "machine": info, "versions": vers, "update_modes": {m: MODES[m] for m in modes}, "results": summary,
            "argv": sys.argv[1:],
            "extra": {k: {"median": median(v), "runs": v} for k, v in extras.items()},
            "elapsed_s": elapsed,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
