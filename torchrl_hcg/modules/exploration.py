"""The exploration of baselines HER: Gaussian action noise plus uniformly random actions."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type


class GaussianEpsilonExploration(TensorDictModuleBase):
    """``a ← clip(a + noise_eps·max_action·N(0, I))``, then with probability ``random_eps``
    ``a ← U(-max_action, max_action)`` (baselines' ``_random_action`` mixing).

    While :attr:`random_only` is set, every action is the uniformly random one (mrl's
    ``initial_explore``: the first training steps act at random; the trainer sets it, see
    ``explore.initial_random_steps``). It is a buffer, so a collector's worker copies receive
    it with the weights; the same draws are made either way, so the random stream does not
    depend on it.

    Active only under ``ExplorationType.RANDOM`` (the collector's default); under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` it passes actions through. The
    noise is drawn on ``generator``'s device (the cpu, torch's global generator, by default)
    and moved to the action's device.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> expl = GaussianEpsilonExploration(noise_eps=0.2, random_eps=0.3)
        >>> td = TensorDict({"action": torch.zeros(4, 2)}, [4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     bool((expl(td.clone())["action"] == 0).all())
        True
        >>> expl.random_only = True  # every action uniform in [-1, 1], whatever the actor's
        >>> a = expl(TensorDict({"action": torch.zeros(1000, 2)}, [1000]))["action"]
        >>> bool((a.abs() > 0.5).float().mean() > 0.4)
        True
    """

    def __init__(
        self,
        noise_eps: float = 0.2,
        random_eps: float = 0.3,
        max_action: float = 1.0,
        *,
        action_key: NestedKey = "action",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if noise_eps < 0:
            raise ValueError(f"noise_eps must be >= 0, got {noise_eps}.")
        if not 0.0 <= random_eps <= 1.0:
            raise ValueError(f"random_eps must be in [0, 1], got {random_eps}.")
        self.noise_eps = noise_eps
        self.random_eps = random_eps
        self.max_action = max_action
        self.action_key = action_key
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        self.generator = generator
        self.register_buffer("_random_only", torch.zeros((), dtype=torch.bool))

    @property
    def random_only(self) -> bool:
        """Whether every action is uniformly random (set in place: worker copies share it)."""
        return bool(self._random_only)

    @random_only.setter
    def random_only(self, value: bool) -> None:
        self._random_only.fill_(bool(value))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        action = tensordict.get(self.action_key)
        g = self.generator
        # drawn on the generator's device (torch's cpu generator by default) and moved to the
        # action's: a GPU policy explores with the same noise as a cpu one, and the noise's
        # state is the cpu generator's, which checkpoints hold
        draw = {"dtype": action.dtype, "device": g.device if g is not None else torch.device("cpu")}
        noise = torch.randn(action.shape, generator=g, **draw).to(action.device)
        action = (action + self.noise_eps * self.max_action * noise).clamp(-self.max_action, self.max_action)
        lead = action.shape[:-1]
        use_random = torch.rand(lead, generator=g, device=draw["device"]).to(action.device) < self.random_eps
        use_random = use_random | self._random_only.to(action.device)  # no host sync on a GPU
        random_action = (torch.rand(action.shape, generator=g, **draw).to(action.device) * 2 - 1) * self.max_action
        action = torch.where(use_random.unsqueeze(-1), random_action, action)
        tensordict.set(self.action_key, action)
        return tensordict
