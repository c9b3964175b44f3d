from torchrl_hcg.utils.plotting import plot_success
from torchrl_hcg.utils.run_logger import RunLogger

__all__ = ["RunLogger", "plot_success"]
