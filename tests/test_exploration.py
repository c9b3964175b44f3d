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


def test_random_only_makes_every_action_uniform_with_the_same_draws():
    """``random_only`` (the initial random phase): every action U(-max, max) whatever the actor's,
    mean 0 and std max/sqrt(3); the generator advances exactly as without it, so the noise
    stream after the phase does not depend on its length."""
    expl = GaussianEpsilonExploration(noise_eps=0.0, random_eps=0.0, max_action=2.0)
    td = TensorDict({"action": torch.full((20000, 4), 0.7)}, [20000])
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    expl.generator = g1
    with set_exploration_type(ExplorationType.RANDOM):
        assert bool((expl(td.clone())["action"] == 0.7).all())  # no noise, no random actions
        expl.random_only = True
        assert expl.random_only and bool(expl._random_only)
        a = expl(td.clone())["action"]
    assert bool((a.abs() <= 2).all()) and not bool((a == 0.7).any())
    assert abs(a.mean().item()) < 0.02 and abs(a.std().item() - 2 / 3**0.5) < 0.02
    expl.random_only = False
    expl.generator = g2
    with set_exploration_type(ExplorationType.RANDOM):
        expl(td.clone())
        expl(td.clone())
    assert torch.equal(g1.get_state(), g2.get_state())
    # a buffer: worker copies of the policy receive it with the weights
    assert "_random_only" in dict(expl.named_buffers())
