from torchrl_hcg.data.buffer import make_episode_buffer
from torchrl_hcg.data.cher import CHERSampler, greedy_select
from torchrl_hcg.data.curriculum import ClusterSkewedGMM
from torchrl_hcg.data.ebp import EBPSampler, trajectory_energy
from torchrl_hcg.data.hcg_sampler import HCGSampler
from torchrl_hcg.data.hcg_updater import HCGUpdater, ValidityLoss
from torchrl_hcg.data.her import HERSampler, read_storage
from torchrl_hcg.data.neighbour_index import NeighbourIndex
from torchrl_hcg.data.neighbour_query import NeighbourQuery
from torchrl_hcg.data.relabel import HERRelabel
from torchrl_hcg.data.relative_goal import RelativeGoal
from torchrl_hcg.data.replay_index import ReplayNeighbourIndex

__all__ = [
    "CHERSampler",
    "ClusterSkewedGMM",
    "EBPSampler",
    "HCGSampler",
    "HCGUpdater",
    "HERRelabel",
    "HERSampler",
    "NeighbourIndex",
    "NeighbourQuery",
    "RelativeGoal",
    "ReplayNeighbourIndex",
    "ValidityLoss",
    "greedy_select",
    "make_episode_buffer",
    "read_storage",
    "trajectory_energy",
]
