"""Control policies evaluated exactly like a trained agent, to read success curves against.

On the Fetch object tasks a share of the evaluation episodes starts with the object already
within the goal tolerance, so a policy that does nothing has a non-zero success rate. A
curve is only evidence of learning where it rises above that control on the *same*
evaluation episodes.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_hcg.envs import make_goal_env
from torchrl_hcg.envs.goal_env import horizon as task_horizon
from torchrl_hcg.trainers.builder import EVAL_SEED_OFFSET
from torchrl_hcg.trainers.ddpg import evaluate_episodes
from torchrl_hcg.utils.plotting import run_folder

logger = logging.getLogger(__name__)


def zero_action_successes(
    env_name: str,
    seed: int,
    epochs: int,
    *,
    test_episodes: int = 10,
    env_kwargs: Mapping[str, Any] | None = None,
) -> list[float]:
    """Per-epoch success rate of the all-zero action on the evaluation episodes a run with
    ``seed`` sees (its evaluation env is seeded ``seed + 10_000`` and plays
    ``test_episodes`` episodes per epoch, success read at the last step).

    Examples:
        >>> zero_action_successes("PointMassGoal-v0", seed=0, epochs=2, test_episodes=3)
        [0.0, 0.0]
    """
    if epochs < 1 or test_episodes < 1:
        raise ValueError(f"epochs and test_episodes must be >= 1, got {epochs} and {test_episodes}.")
    env = make_goal_env(env_name, seed=seed + EVAL_SEED_OFFSET, **dict(env_kwargs or {}))
    T = env.horizon if hasattr(env, "horizon") else task_horizon(env_name)
    action_shape = env.full_action_spec[env.action_key].shape

    def zero(td: TensorDictBase) -> TensorDictBase:
        return td.set(env.action_key, torch.zeros(action_shape, dtype=torch.float32))

    out = [evaluate_episodes(env, zero, T, test_episodes)["eval/success_rate"] for _ in range(epochs)]
    env.close()
    return out


def write_zero_action_runs(
    root: str | os.PathLike,
    env_name: str,
    seeds: list[int],
    epochs: int,
    steps_per_epoch: int,
    *,
    test_episodes: int = 10,
    method: str = "zero_action",
) -> list[Path]:
    """Writes ``root/<env_name>/<method>/seed<k>/metrics.jsonl`` per seed (``env_steps`` =
    epoch × ``steps_per_epoch``), the layout of training runs, so the control appears as
    one more method in ``recipes/plot_results.py``'s figures and tables."""
    paths = []
    for s in seeds:
        d = run_folder(root, env_name, method, s)
        d.mkdir(parents=True, exist_ok=True)
        rows = zero_action_successes(env_name, s, epochs, test_episodes=test_episodes)
        (d / "metrics.jsonl").write_text("".join(
            json.dumps({"step": (i + 1) * steps_per_epoch, "env_steps": (i + 1) * steps_per_epoch,
                        "epoch": i + 1, "eval/success_rate": v}) + "\n" for i, v in enumerate(rows)))
        logger.info("%s seed %d: zero-action success %s", env_name, s, rows)
        paths.append(d)
    return paths
