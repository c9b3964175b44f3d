"""torchrl-hcg: Hindsight Curriculum Generation and HER baselines as TorchRL components.

Subpackages: ``envs`` (goal tasks, rewards), ``data`` (episode buffer, samplers, relabel
and relative-goal transforms, neighbour index, curriculum), ``modules`` (networks,
normaliser, exploration), ``objectives`` (DDPG and HCG losses), ``trainers`` (the loop,
the HCG hook, the config builder), ``utils`` (logging, plots, experiment grid).
"""

__version__ = "0.1.0"
