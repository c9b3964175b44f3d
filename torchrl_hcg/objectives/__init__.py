from torchrl_hcg.objectives.bounds import augmented_distance, hcg_next_value, likelihood, lipschitz_bound
from torchrl_hcg.objectives.ddpg import GoalDDPGLoss
from torchrl_hcg.objectives.hcg import HCGDDPGLoss, native_bf16, resolve_neighbour_dtype
from torchrl_hcg.objectives.value import ClippedTD0Estimator, HCGValueEstimator, TargetQValues

__all__ = ["ClippedTD0Estimator", "GoalDDPGLoss", "HCGDDPGLoss", "HCGValueEstimator", "TargetQValues",
           "augmented_distance", "hcg_next_value", "likelihood", "lipschitz_bound", "native_bf16",
           "resolve_neighbour_dtype"]
