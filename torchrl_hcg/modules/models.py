"""Goal-conditioned actor and critic networks that normalise their inputs inside the model."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from torchrl_hcg.modules.normalizer import RunningNormalizer

GOAL_INPUTS = ("absolute", "relative", "both")


class GoalNormalizer(nn.Module):
    """Normalisers of observation, goal and relative goal, shared by actor and critic.

    ``goal_input`` selects what the networks see: the desired goal g (``"absolute"``),
    the relative goal g̃ = g - g_s (``"relative"``) or both concatenated (``"both"``).
    The relative goal is always computed here from the current ``desired_goal`` and
    ``achieved_goal``, so it is never stale after hindsight relabelling.

    Examples:
        >>> import torch
        >>> norm = GoalNormalizer(obs_dim=4, goal_dim=2, goal_input="both")
        >>> norm.features(torch.zeros(3, 4), torch.ones(3, 2), torch.zeros(3, 2)).shape
        torch.Size([3, 8])
    """

    def __init__(self, obs_dim: int, goal_dim: int, goal_input: str = "absolute", **norm_kwargs) -> None:
        super().__init__()
        if goal_input not in GOAL_INPUTS:
            raise ValueError(f"goal_input must be one of {GOAL_INPUTS}, got {goal_input!r}.")
        self.goal_input = goal_input
        self.obs_dim = obs_dim
        self.goal_dim = goal_dim
        self.obs = RunningNormalizer(obs_dim, **norm_kwargs)
        self.goal = RunningNormalizer(goal_dim, **norm_kwargs)
        self.rel_goal = RunningNormalizer(goal_dim, **norm_kwargs)

    @property
    def feature_dim(self) -> int:
        return self.obs_dim + self.goal_dim * (2 if self.goal_input == "both" else 1)

    @torch.no_grad()
    def update(self, observation: torch.Tensor, desired_goal: torch.Tensor, achieved_goal: torch.Tensor) -> None:
        self.obs.update(observation)
        self.goal.update(desired_goal)
        self.rel_goal.update(desired_goal - achieved_goal)

    def update_from(self, td: TensorDictBase) -> None:
        self.update(td.get("observation"), td.get("desired_goal"), td.get("achieved_goal"))

    def features(
        self, observation: torch.Tensor, desired_goal: torch.Tensor, achieved_goal: torch.Tensor
    ) -> torch.Tensor:
        parts = [self.obs(observation)]
        if self.goal_input in ("absolute", "both"):
            parts.append(self.goal(desired_goal))
        if self.goal_input in ("relative", "both"):
            parts.append(self.rel_goal(desired_goal - achieved_goal))
        return torch.cat(parts, -1)


def _mlp(in_features: int, out_features: int, hidden: Sequence[int], layer_norm: bool) -> MLP:
    """TorchRL's MLP with ReLU; ``layer_norm`` adds a LayerNorm after each hidden Linear
    (Linear -> LayerNorm -> ReLU, as mrl's Fetch networks). LayerNorm has no random
    initialisation, so the Linear layers draw the same weights either way."""
    norm = {}
    if layer_norm:
        norm = dict(norm_class=nn.LayerNorm, norm_kwargs=[{"normalized_shape": int(h)} for h in hidden])
    return MLP(in_features=in_features, out_features=out_features, num_cells=list(hidden),
               activation_class=nn.ReLU, **norm)


class GoalActorNet(nn.Module):
    """Deterministic policy π(s, g) = max_action · tanh(MLP(normalised features)).

    Examples:
        >>> import torch
        >>> actor = GoalActorNet(GoalNormalizer(obs_dim=4, goal_dim=2), action_dim=3, hidden=(8,), max_action=2.0)
        >>> obs = torch.randn(5, 4, generator=torch.Generator().manual_seed(0))
        >>> action = actor(obs, torch.zeros(5, 2), torch.zeros(5, 2))
        >>> action.shape, bool(action.abs().max() <= 2.0)
        (torch.Size([5, 3]), True)
        >>> with torch.no_grad():  # a last layer that outputs 0, 20 and -20 whatever the input
        ...     _ = actor.mlp[-1].weight.zero_(), actor.mlp[-1].bias.copy_(torch.tensor([0.0, 20.0, -20.0]))
        >>> actor(obs, torch.zeros(5, 2), torch.zeros(5, 2))[0].detach()  # 2 * tanh(.)
        tensor([ 0.,  2., -2.])
    """

    def __init__(
        self,
        normalizer: GoalNormalizer,
        action_dim: int,
        hidden: Sequence[int] = (256, 256, 256),
        max_action: float = 1.0,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.max_action = max_action
        self.mlp = _mlp(normalizer.feature_dim, action_dim, hidden, layer_norm)

    def forward(
        self, observation: torch.Tensor, desired_goal: torch.Tensor, achieved_goal: torch.Tensor
    ) -> torch.Tensor:
        x = self.normalizer.features(observation, desired_goal, achieved_goal)
        return self.max_action * torch.tanh(self.mlp(x))


class GoalCriticNet(nn.Module):
    """Q(s, g, a) = MLP([normalised features, a / max_action]).

    Examples:
        >>> import torch
        >>> critic = GoalCriticNet(GoalNormalizer(obs_dim=4, goal_dim=2), action_dim=2, hidden=(8,), max_action=2.0)
        >>> obs, goal = torch.zeros(5, 4), torch.zeros(5, 2)
        >>> critic(obs, goal, goal, torch.ones(5, 2)).shape
        torch.Size([5, 1])
        >>> linear = GoalCriticNet(GoalNormalizer(4, 2), action_dim=2, hidden=(), max_action=2.0)
        >>> linear.mlp[0]  # no hidden layer: Q is linear in its 4 + 2 features and the 2 scaled actions
        Linear(in_features=8, out_features=1, bias=True)
        >>> with torch.no_grad():  # Q = sum of the scaled actions + 1
        ...     _ = linear.mlp[0].weight.copy_(torch.tensor([[0.0] * 6 + [1.0, 1.0]])), linear.mlp[0].bias.fill_(1.0)
        >>> linear(obs[:1], goal[:1], goal[:1], torch.tensor([[2.0, -1.0]])).detach()  # 2/2 - 1/2 + 1
        tensor([[1.5000]])
    """

    def __init__(
        self,
        normalizer: GoalNormalizer,
        action_dim: int,
        hidden: Sequence[int] = (256, 256, 256),
        max_action: float = 1.0,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        self.normalizer = normalizer
        self.max_action = max_action
        self.mlp = _mlp(normalizer.feature_dim + action_dim, 1, hidden, layer_norm)

    def forward(
        self, observation: torch.Tensor, desired_goal: torch.Tensor, achieved_goal: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        x = self.normalizer.features(observation, desired_goal, achieved_goal)
        return self.mlp(torch.cat([x, action / self.max_action], -1))


GOAL_KEYS = ["observation", "desired_goal", "achieved_goal"]


def make_goal_actor_critic(
    obs_dim: int,
    goal_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = (256, 256, 256),
    max_action: float = 1.0,
    goal_input: str = "absolute",
    norm_eps: float = 0.01,
    norm_clip: float = 5.0,
    clip_obs: float = 200.0,
    layer_norm: bool = False,
) -> tuple[TensorDictModule, TensorDictModule, GoalNormalizer]:
    """Builds the baselines HER actor and critic (3×256 ReLU MLPs) with one shared normaliser.
    ``layer_norm`` puts a LayerNorm after each hidden Linear of both (mrl's networks).

    Returns ``(actor, critic, normalizer)``: ``actor`` reads ``observation``,
    ``desired_goal``, ``achieved_goal`` and writes ``action``; ``critic`` also reads
    ``action`` and writes ``state_action_value``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor, critic, norm = make_goal_actor_critic(4, 2, 2, hidden=(32, 32))
        >>> td = TensorDict({"observation": torch.zeros(5, 4), "desired_goal": torch.zeros(5, 2),
        ...                  "achieved_goal": torch.zeros(5, 2)}, [5])
        >>> critic(actor(td))["state_action_value"].shape
        torch.Size([5, 1])
    """
    normalizer = GoalNormalizer(obs_dim, goal_dim, goal_input, eps=norm_eps, clip_range=norm_clip, clip_input=clip_obs)
    actor = TensorDictModule(
        GoalActorNet(normalizer, action_dim, hidden, max_action, layer_norm), in_keys=list(GOAL_KEYS),
        out_keys=["action"],
    )
    critic = TensorDictModule(
        GoalCriticNet(normalizer, action_dim, hidden, max_action, layer_norm),
        in_keys=[*GOAL_KEYS, "action"],
        out_keys=["state_action_value"],
    )
    return actor, critic, normalizer
