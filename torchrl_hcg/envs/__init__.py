"""Goal-conditioned environments and their vectorised sparse rewards."""

from torchrl_hcg.envs.goal_env import GOAL_KEYS, GOAL_TASKS, horizon, make_goal_env, task_family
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
    "FetchReward",
    "GoalReward",
    "HandReachReward",
    "HandReward",
    "PointMassGoalEnv",
    "PointMassReward",
    "horizon",
    "make_goal_env",
    "make_reward_fn",
    "task_family",
]
