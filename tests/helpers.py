"""Synthetic episodes whose values encode where they came from."""
import subprocess
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

#: seconds a test waits for a subprocess (a script, a recipe run) before failing: a guard
#: against hangs, not a speed check. On a starved CPU (the suite at nice 19 beside a training
#: run) starting a script that imports torch took more than the 120 s once used here
#: (docs/lab-notes.md §16), so the guard is generous.
SUBPROCESS_TIMEOUT = 900

#: the recipe's hydra config folder
RECIPE_CONFIG = str(Path(__file__).resolve().parents[1] / "recipes" / "config")


def recipe_config(*overrides: str):
    """The recipe's config composed from ``overrides``, as ``python recipes/ddpg_hcg.py`` composes it."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=RECIPE_CONFIG, version_base=None):
        return compose("ddpg_hcg", overrides=list(overrides))


def coded_episodes(episode_ids, horizon: int, goal_dim: int = 2) -> TensorDict:
    """Episodes [n, T] whose post-step achieved goal at step t is (episode id, t + 1, 0, ...)."""
    ids = torch.as_tensor(episode_ids, dtype=torch.float32)
    n = ids.numel()
    t = torch.arange(horizon, dtype=torch.float32)
    ag_next = torch.zeros(n, horizon, goal_dim)
    ag_next[..., 0] = ids[:, None]
    ag_next[..., 1] = t + 1
    ag = ag_next.clone()
    ag[..., 1] = t
    done = torch.zeros(n, horizon, 1, dtype=torch.bool)
    done[:, -1] = True
    goal = torch.full((n, horizon, goal_dim), -100.0)
    obs = torch.stack([ids[:, None].expand(n, horizon), t.expand(n, horizon)], -1)
    return TensorDict(
        {
            "observation": obs,
            "achieved_goal": ag,
            "desired_goal": goal,
            "action": torch.zeros(n, horizon, 2),
            "next": {
                "observation": obs,
                "achieved_goal": ag_next,
                "desired_goal": goal.clone(),
                "reward": -torch.ones(n, horizon, 1),
                "done": done,
                "truncated": done.clone(),
                "terminated": torch.zeros(n, horizon, 1, dtype=torch.bool),
            },
        },
        [n, horizon],
    )


def l2_reward(threshold: float = 0.5):
    def reward(ag, dg):
        return -((ag - dg).norm(dim=-1, keepdim=True) > threshold).float()

    return reward


def poison_second_collect(monkeypatch) -> None:
    """Makes the trainer's second collected batch all-NaN observations (``split_episodes``
    wrapped), to check that NaN is caught before anything stores it."""
    import torchrl_hcg.trainers.ddpg as ddpg_mod

    split, calls = ddpg_mod.split_episodes, {"n": 0}

    def poisoned(batch, horizon):
        eps = split(batch, horizon)
        calls["n"] += 1
        if calls["n"] == 2:
            eps.set("observation", torch.full_like(eps.get("observation"), float("nan")))
        return eps

    monkeypatch.setattr(ddpg_mod, "split_episodes", poisoned)


def autogroup_writable() -> bool:
    """Whether a process may set its session's autogroup nice here (a kernel or container may refuse)."""
    out = subprocess.run([sys.executable, "-c", "open('/proc/self/autogroup', 'w').write('0')"],
                         capture_output=True, start_new_session=True, timeout=SUBPROCESS_TIMEOUT)
    return out.returncode == 0


def same_history(h0: list[dict], h1: list[dict]) -> bool:
    """Two runs' histories hold the same keys and values, a NaN equal to a NaN (a diagnostic with
    nothing to average in an epoch, such as ``train/hcg/unfamiliar_bound_gap``, is NaN)."""
    def same(a, b) -> bool:
        both_nan = isinstance(a, float) and isinstance(b, float) and a != a and b != b
        return both_nan or a == b

    return len(h0) == len(h1) and all(
        r0.keys() == r1.keys() and all(same(r0[k], r1[k]) for k in r0) for r0, r1 in zip(h0, h1))
