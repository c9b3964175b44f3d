from torchrl_hcg.data.buffer import make_episode_buffer
from torchrl_hcg.data.her import HERSampler, read_storage
from torchrl_hcg.data.relabel import HERRelabel

__all__ = ["HERRelabel", "HERSampler", "make_episode_buffer", "read_storage"]
