"""Synthetic Fetch-sized episodes for benchmarks (random walks: trajectory-like, fast to make)."""
from __future__ import annotations

import torch
from tensordict import TensorDict


def random_walk_episodes(
    n: int, horizon: int, obs_dim: int, goal_dim: int, action_dim: int, *, seed: int = 0
) -> TensorDict:
    """``n`` episodes ``[n, T]`` whose observations and achieved goals drift smoothly."""
    g = torch.Generator().manual_seed(seed)
    start = torch.randn(n, 1, obs_dim, generator=g)
    steps = 0.1 * torch.randn(n, horizon + 1, obs_dim, generator=g)
    obs = start + steps.cumsum(1)
    ag = obs[..., :goal_dim] * 0.1
    goal = 0.1 * torch.randn(n, 1, goal_dim, generator=g).expand(n, horizon, goal_dim)
    done = torch.zeros(n, horizon, 1, dtype=torch.bool)
    done[:, -1] = True
    reward = -((ag[:, 1:] - goal).norm(dim=-1, keepdim=True) > 0.05).float()
    return TensorDict(
        {
            "observation": obs[:, :-1],
            "achieved_goal": ag[:, :-1],
            "desired_goal": goal.clone(),
            "action": torch.rand(n, horizon, action_dim, generator=g) * 2 - 1,
            "step_count": torch.arange(horizon).expand(n, horizon).unsqueeze(-1),
            "next": {
                "observation": obs[:, 1:],
                "achieved_goal": ag[:, 1:],
                "desired_goal": goal.clone(),
                "reward": reward,
                "done": done,
                "truncated": done.clone(),
                "terminated": torch.zeros(n, horizon, 1, dtype=torch.bool),
                "is_success": reward == 0,
            },
        },
        [n, horizon],
    )
