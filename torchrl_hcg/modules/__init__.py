from torchrl_hcg.modules.exploration import GaussianEpsilonExploration
from torchrl_hcg.modules.models import (
    GOAL_INPUTS,
    GoalActorNet,
    GoalCriticNet,
    GoalNormalizer,
    make_goal_actor_critic,
)
from torchrl_hcg.modules.normalizer import RunningNormalizer

__all__ = [
    "GOAL_INPUTS",
    "GaussianEpsilonExploration",
    "GoalActorNet",
    "GoalCriticNet",
    "GoalNormalizer",
    "RunningNormalizer",
    "make_goal_actor_critic",
]
