"""Pure tensor maps shared by ``data/`` and ``objectives/``: the geometry of augmented states.

This module sits below every other subpackage (it imports only torch), so the replay side
(:mod:`torchrl_hcg.data`: the neighbour index, the curriculum sampler) and the loss side
(:mod:`torchrl_hcg.objectives`: the value bound) share one definition of

* the relative goal ``g~ = g - g_s`` of Section 3.1 (:func:`relative_goal`) and the goal
  coordinate an augmented state is indexed and clustered by (:func:`goal_feature`),
* the distance between augmented states of Eq. 3 (:func:`augmented_distance`).

Example:
    >>> import torch
    >>> from torchrl_hcg.functional import augmented_distance, goal_feature
    >>> g, ag = torch.tensor([[1.0, 1.0]]), torch.tensor([[0.5, 0.0]])
    >>> goal_feature(g, ag, "relative")
    tensor([[0.5000, 1.0000]])
    >>> augmented_distance(torch.zeros(1, 1), goal_feature(g, ag), torch.ones(1, 1), torch.zeros(1, 2), 1.0)
    tensor([2.1180])
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["GOAL_SPACES", "augmented_distance", "goal_feature", "relative_goal"]

#: the goal coordinates of an augmented state: ``g - g_s`` (Section 3.1) or ``g`` (the ablation)
GOAL_SPACES = ("relative", "absolute")


def _check_finite_nonneg(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TypeError(f"{name} must be a float, got {type(value).__name__}.")
    if math.isnan(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative number, got {value}.")


def relative_goal(desired_goal: Tensor, achieved_goal: Tensor) -> Tensor:
    """The relative goal ``g~ = g - g_s`` (Section 3.1), component-wise on the stored goal.

    Example:
        >>> import torch
        >>> relative_goal(torch.tensor([1.0, 2.0]), torch.tensor([0.5, 0.5]))
        tensor([0.5000, 1.5000])
    """
    return desired_goal - achieved_goal


def goal_feature(desired_goal: Tensor, achieved_goal: Tensor, goal_space: str = "relative") -> Tensor:
    """The raw goal coordinate of an augmented state: ``g - g_s`` (``"relative"``) or ``g``.

    Example:
        >>> import torch
        >>> goal_feature(torch.tensor([1.0]), torch.tensor([0.25]), "absolute")
        tensor([1.])
    """
    if goal_space == "relative":
        return relative_goal(desired_goal, achieved_goal)
    if goal_space == "absolute":
        return desired_goal
    raise ValueError(f"goal_space must be one of {GOAL_SPACES}, got {goal_space!r}.")


def augmented_distance(
    state: Tensor,
    rel_goal: Tensor,
    nb_state: Tensor,
    nb_rel_goal: Tensor,
    state_weight: float,
) -> Tensor:
    """Distance between augmented states (Eq. 3).

    ``d((s, g~), (s', g~')) = l * ||s - s'||_2 + ||g~ - g~'||_2`` with ``l = state_weight``.

    Args:
        state: query states, ``[*B, Ds]``.
        rel_goal: query relative goals, ``[*B, Dg]``.
        nb_state: neighbour states, either ``[*B, Ds]`` (one neighbour per query) or
            ``[*B, n, Ds]`` (``n`` neighbours per query; the query is broadcast).
        nb_rel_goal: neighbour relative goals, same leading shape as ``nb_state``.
        state_weight: the weight ``l >= 0`` of the state term.

    Returns:
        The distances, shaped like ``nb_state`` without its last dimension
        (``[*B]`` or ``[*B, n]``).

    Example:
        >>> import torch
        >>> s, g = torch.zeros(1, 2), torch.zeros(1, 1)
        >>> nb_s = torch.tensor([[[3.0, 4.0]]])   # ||.|| = 5
        >>> nb_g = torch.tensor([[[2.0]]])        # ||.|| = 2
        >>> augmented_distance(s, g, nb_s, nb_g, state_weight=0.5)  # 0.5 * 5 + 2
        tensor([[4.5000]])
    """
    _check_finite_nonneg("state_weight", state_weight)
    if nb_state.shape[:-1] != nb_rel_goal.shape[:-1]:
        raise ValueError(
            f"nb_state and nb_rel_goal must have the same leading shape, got "
            f"{tuple(nb_state.shape)} and {tuple(nb_rel_goal.shape)}."
        )
    if state.shape[-1] != nb_state.shape[-1]:
        raise ValueError(
            f"state and nb_state must share their last (feature) dimension, got "
            f"state {tuple(state.shape)} and nb_state {tuple(nb_state.shape)}."
        )
    if rel_goal.shape[-1] != nb_rel_goal.shape[-1]:
        raise ValueError(
            f"rel_goal and nb_rel_goal must share their last (feature) dimension, got "
            f"rel_goal {tuple(rel_goal.shape)} and nb_rel_goal {tuple(nb_rel_goal.shape)}."
        )
    if state.shape[:-1] != rel_goal.shape[:-1]:
        raise ValueError(
            f"state and rel_goal must have the same batch shape, got "
            f"{tuple(state.shape)} and {tuple(rel_goal.shape)}."
        )
    if nb_state.dim() == state.dim() + 1:
        state = state.unsqueeze(-2)
        rel_goal = rel_goal.unsqueeze(-2)
    elif nb_state.dim() != state.dim():
        raise ValueError(
            f"nb_state must be [*B, Ds] or [*B, n, Ds] for a state of shape "
            f"{tuple(state.shape)}, got {tuple(nb_state.shape)}."
        )
    d_state = torch.linalg.vector_norm(state - nb_state, dim=-1)
    d_goal = torch.linalg.vector_norm(rel_goal - nb_rel_goal, dim=-1)
    return state_weight * d_state + d_goal
