import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hcg.modules import GaussianEpsilonExploration


def test_noise_and_random_actions_statistics():
    torch.manual_seed(0)
    expl = GaussianEpsilonExploration(noise_eps=0.2, random_eps=0.3, max_action=1.0)
    td = TensorDict({"action": torch.zeros(20000, 4)}, [20000])
    with set_exploration_type(ExplorationType.RANDOM):
        a = expl(td.clone())["action"]
    assert bool((a.abs() <= 1).all())
    # noisy (not random) actions have std 0.2; random ones are U(-1, 1), std 1/sqrt(3)
    std = a.std(0).mean().item()
    expected = (0.7 * 0.2**2 + 0.3 / 3) ** 0.5
    assert abs(std - expected) < 0.01


def test_deterministic_mode_passes_through():
    expl = GaussianEpsilonExploration()
    td = TensorDict({"action": torch.full((5, 2), 0.5)}, [5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert bool((expl(td.clone())["action"] == 0.5).all())


def test_bad_values():
    import pytest

    with pytest.raises(ValueError, match="random_eps"):
        GaussianEpsilonExploration(random_eps=1.5)
    with pytest.raises(ValueError, match="noise_eps"):
        GaussianEpsilonExploration(noise_eps=-0.1)
