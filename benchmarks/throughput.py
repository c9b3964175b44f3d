"""Throughput benchmark of torchrl-hcg against plain references, measured in one run.

Three ratios (ours / reference), each with a goal:

(a) collector     env steps/s of the trainer's TorchRL collector (exploring policy) over a
                  raw gymnasium loop that calls the same actor network per step.   goal >= 0.8
(b) update        gradient steps/s of ``trainer.update()`` (buffer sampling + HER relabel +
                  loss + backward + Adam) over a minimal plain-PyTorch DDPG update.  goal >= 0.9
(c) train loop    env steps/s of collect()+update() cycles over Stable-Baselines3
                  DDPG + HerReplayBuffer with matched settings.                    goal >= 2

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
import platform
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

GOALS = {"collector": 0.8, "update": 0.9, "train_loop": 2.0}


@dataclass
class Sizes:
    repeats: int
    a_steps: int  # env steps per (a) measurement
    b_updates: int  # updates_per_cycle of the (b) trainer; one update() call per measurement
    b_calls: int  # update() calls per (b) measurement
    b_prefill_episodes: int
    c_steps: int  # env steps per (c) measurement (a multiple of 2*T)
    c_warm_episodes: int  # untimed warm-up (also SB3's learning_starts, in episodes)


FULL = Sizes(repeats=3, a_steps=1000, b_updates=40, b_calls=2, b_prefill_episodes=20, c_steps=2000, c_warm_episodes=6)
QUICK = Sizes(repeats=2, a_steps=300, b_updates=40, b_calls=1, b_prefill_episodes=6, c_steps=400, c_warm_episodes=4)


# ---------------------------------------------------------------------- machine / versions
def machine_info(threads: int) -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and cpu in ("unknown", "", "x86_64"):
                    cpu = line.split(":", 1)[1].strip()
                if line.startswith("flags") and not flags:
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return {
        "cpu": cpu,
        "isa": [f for f in ("avx2", "avx512f", "amx_bf16") if f in flags],
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "torch_threads": torch.get_num_threads(),
        "requested_threads": threads,
        "loadavg": [round(x, 2) for x in load],
        "python": platform.python_version(),
    }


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


def trainer_config(env_id: str, *, updates: int, replay_size: int = 1_000_000) -> dict:
    return {
        "seed": 0,
        "device": "cpu",
        "env": {"name": env_id, "num_workers": 1},
        "replay": {"kind": "her", "strategy": "future", "replay_k": 4, "size": replay_size},
        "model": {"hidden": [256, 256, 256]},
        "trainer": {
            "episodes_per_cycle": 2,
            "updates_per_cycle": updates,
            "batch_size": 256,
            "test_episodes": 1,
            "checkpoint_every": 0,
        },
    }


# ---------------------------------------------------------------------- (a) collector
class CollectorBench:
    """Ours: iterate the trainer's collector. Reference: raw gymnasium + the same actor."""

    def __init__(self, env_id: str, steps: int) -> None:
        import gymnasium
        import gymnasium_robotics

        from torchrl_hcg.trainers import build_trainer

        gymnasium.register_envs(gymnasium_robotics)
        self.trainer = build_trainer(trainer_config(env_id, updates=0, replay_size=10_000))
        self.T = self.trainer.horizon
        self.per_batch = self.trainer.config.episodes_per_cycle * self.T
        self.n_batches = max(1, round(steps / self.per_batch))
        self.iter = iter(self.trainer.collector)
        self.net = self.trainer.policy.module  # GoalActorNet: forward(observation, desired_goal, achieved_goal)
        expl = self.trainer.collector.policy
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
                 polyak: float = 0.95, updates_per_target: int = 40) -> None:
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
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-3)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=1e-3)
        self.s = torch.randn(batch, in_dim, generator=g)
        self.a = torch.rand(batch, action_dim, generator=g) * 2 - 1
        self.r = -(torch.rand(batch, 1, generator=g) < 0.5).float()
        self.s2 = torch.randn(batch, in_dim, generator=g)
        self.gamma, self.polyak, self.k = gamma, polyak, updates_per_target
        self.clip = -1.0 / (1.0 - gamma)

    def step(self) -> None:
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
    def __init__(self, env_id: str, sizes: Sizes) -> None:
        from torchrl_hcg.trainers import build_trainer

        self.trainer = build_trainer(trainer_config(env_id, updates=sizes.b_updates))
        for _ in range(max(1, sizes.b_prefill_episodes // self.trainer.config.episodes_per_cycle)):
            self.trainer.collect()
        self.calls = sizes.b_calls
        norm = self.trainer.normalizer
        action_dim = self.trainer.collector.env.action_spec.shape[-1]
        self.plain = PlainDDPG(norm.feature_dim, action_dim, updates_per_target=sizes.b_updates)
        self.n = sizes.b_updates
        self.trainer.update()  # warm-up
        self.plain.run(self.n)

    def ours(self) -> float:
        tr = self.trainer

        def run() -> int:
            g0 = tr.counters.grad_steps
            for _ in range(self.calls):
                tr.update()
            return tr.counters.grad_steps - g0

        return timed(run)

    def ref(self) -> float:
        return timed(lambda: self.plain.run(self.n * self.calls))


# ---------------------------------------------------------------------- (c) training loop
class LoopBench:
    """Ours: collect()+update() cycles (2 episodes, 40 updates). Reference: SB3 DDPG + HER."""

    def __init__(self, env_id: str, sizes: Sizes, threads: int) -> None:
        from torchrl_hcg.trainers import build_trainer

        self.trainer = build_trainer(trainer_config(env_id, updates=40))
        self.T = self.trainer.horizon
        per_cycle = self.trainer.config.episodes_per_cycle * self.T
        self.cycles = max(1, round(sizes.c_steps / per_cycle))
        self.steps = self.cycles * per_cycle
        for _ in range(max(1, sizes.c_warm_episodes // self.trainer.config.episodes_per_cycle)):
            self._cycle()
        self.sb3 = self._make_sb3(env_id, sizes, threads)
        # work done in the timed part only: (env steps, gradient steps) of ours and of SB3
        self.work = {"ours": [0, 0], "sb3": [0, 0]}

    def _cycle(self) -> None:
        self.trainer.collect()
        self.trainer.update()

    def ours(self) -> float:
        tr = self.trainer

        def run() -> int:
            s0, g0 = tr.counters.env_steps, tr.counters.grad_steps
            for _ in range(self.cycles):
                self._cycle()
            self.work["ours"][0] += tr.counters.env_steps - s0
            self.work["ours"][1] += tr.counters.grad_steps - g0
            return tr.counters.env_steps - s0

        return timed(run)

    def _make_sb3(self, env_id: str, sizes: Sizes, threads: int):
        import gymnasium
        import gymnasium_robotics
        from stable_baselines3 import DDPG, HerReplayBuffer
        from stable_baselines3.common.noise import NormalActionNoise

        gymnasium.register_envs(gymnasium_robotics)
        env = gymnasium.make(env_id)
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
            train_freq=(2, "episode"),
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


# ---------------------------------------------------------------------- main
def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--env", default="FetchReach-v4", help="goal env id (default FetchReach-v4)")
    p.add_argument("--quick", action="store_true", help="short smoke mode (< 60 s)")
    p.add_argument("--json", metavar="PATH", help="also write the numbers to PATH")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads of the measured process (default 1)")
    p.add_argument("--repeats", type=int, default=None, help="override the number of repeats")
    p.add_argument("--only", default="abc", help="subset of the ratios to run, e.g. 'ab' (default abc)")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    sizes = copy.copy(QUICK if args.quick else FULL)
    if args.repeats:
        sizes.repeats = args.repeats
    t_start = time.perf_counter()

    info = machine_info(args.threads)
    vers = versions()
    print(f"machine: {info['cpu']} ({', '.join(info['isa']) or 'no avx2'}), {info['cores']} cores "
          f"({info['usable_cores']} usable), torch threads {info['torch_threads']}, loadavg {info['loadavg']}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in vers.items()) + f", python {info['python']}")
    print(f"env {args.env}, mode {'quick' if args.quick else 'full'}, {sizes.repeats} repeats, medians reported")

    sb3_ok = True
    if "c" in args.only:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            sb3_ok = False
            print("SKIP (c): stable-baselines3 is not importable; install it with "
                  "`.venv/bin/pip install \"stable-baselines3>=2.3\"` (the project's `bench` extra).")

    benches: dict[str, tuple[Callable[[], float], Callable[[], float]]] = {}
    extra: dict[str, Callable[[], float]] = {}
    t0 = time.perf_counter()
    if "a" in args.only:
        a = CollectorBench(args.env, sizes.a_steps)
        benches["collector"] = (a.ours, a.raw)
        extra["trainer.collect() env steps/s (collector + buffer extend + normaliser)"] = a.collect
    if "b" in args.only:
        b = UpdateBench(args.env, sizes)
        benches["update"] = (b.ours, b.ref)
    if "c" in args.only and sb3_ok:
        c = LoopBench(args.env, sizes, args.threads)
        benches["train_loop"] = (c.ours, c.ref)
    torch.set_num_threads(args.threads)
    print(f"setup {time.perf_counter() - t0:.1f} s")

    results: dict[str, dict[str, list[float]]] = {k: {"ours": [], "ref": []} for k in benches}
    extras: dict[str, list[float]] = {k: [] for k in extra}
    for r in range(sizes.repeats):
        for name, (ours, ref) in benches.items():
            # alternate which side goes first so that drifting load hits both alike
            order = [("ours", ours), ("ref", ref)] if r % 2 == 0 else [("ref", ref), ("ours", ours)]
            for side, fn in order:
                results[name][side].append(fn())
        for name, fn in extra.items():
            extras[name].append(fn())
        print(f"  repeat {r + 1}/{sizes.repeats}: " + ", ".join(
            f"{n} {v['ours'][-1]:.1f}/{v['ref'][-1]:.1f}" for n, v in results.items()), flush=True)

    labels = {
        "collector": ("(a) collector env steps/s", "raw gymnasium + same actor"),
        "update": ("(b) gradient steps/s", "plain PyTorch DDPG update"),
        "train_loop": ("(c) train loop env steps/s", "SB3 DDPG + HerReplayBuffer"),
    }
    print()
    print(f"{'name':<28} {'ours':>9} {'reference':>10} {'ratio':>7} {'goal':>7}  result   (reference = ...)")
    summary: dict[str, Any] = {}
    for name, v in results.items():
        ours_m, ref_m = median(v["ours"]), median(v["ref"])
        ratio = ours_m / ref_m
        goal = GOALS[name]
        verdict = "PASS" if ratio >= goal else "FAIL"
        label, ref_label = labels[name]
        print(f"{label:<28} {ours_m:>9.1f} {ref_m:>10.1f} {ratio:>7.2f} {'>= ' + str(goal):>7}  "
              f"{verdict:<7}  ({ref_label})")
        summary[name] = {
            "ours": ours_m, "reference": ref_m, "ratio": ratio, "goal": goal, "pass": ratio >= goal,
            "ours_runs": v["ours"], "reference_runs": v["ref"],
            "ratio_runs": [o / f for o, f in zip(v["ours"], v["ref"])],
        }
    for name, xs in extras.items():
        print(f"info: {name}: {median(xs):.1f}")
    if "train_loop" in benches:
        # sanity check that both loops did the same work: 40 gradient steps per 100 env steps
        ours_ratio = c.work["ours"][1] / c.work["ours"][0]
        sb3_ratio = c.work["sb3"][1] / c.work["sb3"][0]
        print(f"info: (c) gradient steps per env step in the timed part: ours {ours_ratio:.3f}, SB3 {sb3_ratio:.3f}; "
              f"torch threads at the end {torch.get_num_threads()}")
        summary["train_loop"]["grad_steps_per_env_step"] = {"ours": ours_ratio, "sb3": sb3_ratio}
    if "c" in args.only and not sb3_ok:
        print("(c) train loop env steps/s: SKIPPED (stable-baselines3 not installed)")
    elapsed = time.perf_counter() - t_start
    print(f"total {elapsed:.1f} s")

    if args.json:
        out = {
            "env": args.env, "mode": "quick" if args.quick else "full", "sizes": vars(sizes),
            "machine": info, "versions": vers, "results": summary,
            "extra": {k: {"median": median(v), "runs": v} for k, v in extras.items()},
            "elapsed_s": elapsed,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
