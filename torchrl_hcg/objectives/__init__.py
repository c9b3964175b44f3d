from torchrl_hcg.objectives.ddpg import GoalDDPGLoss

__all__ = ["GoalDDPGLoss"]
