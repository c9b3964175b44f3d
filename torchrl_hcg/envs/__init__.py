"""Goal-conditioned environments and their vectorised sparse rewards."""

from torchrl_hcg.envs.goal_env import (
    GOAL_KEYS,
    GOAL_TASKS,
    GoalGymEnv,
    env_rng_state,
    horizon,
    make_goal_env,
    set_env_rng_state,
    task_family,
)
from torchrl_hcg.envs.point_mass import PointMassGoalEnv
from torchrl_hcg.envs.rewards import (
    FetchReward,
    GoalReward,
    HandReachReward,
    HandReward,
    PointMassReward,
    make_reward_fn,
)

__all__ = [
    "GOAL_KEYS",
    "GOAL_TASKS",
    "GoalGymEnv",
    "FetchReward",
    "GoalReward",
    "HandReachReward",
    "HandReward",
    "PointMassGoalEnv",
    "PointMassReward",
    "env_rng_state",
    "horizon",
    "make_goal_env",
    "make_reward_fn",
    "set_env_rng_state",
    "task_family",
]
