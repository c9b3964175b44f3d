"""Functional pieces of HCG's value bound (Section 3.2 of the paper, Eqs. 3-6).

These functions are pure tensor maps with no state: a loss module gathers the
neighbours of each next augmented state ``(s_{t+1}, g~)`` (for instance with
:class:`~torchrl_hcg.data.neighbour_index.NeighbourIndex`), evaluates the critic
on them and combines the results with :func:`hcg_next_value`.

Shapes use ``B`` for the batch and ``n`` for the number of neighbours per query.
Neighbour slots that do not hold a neighbour are flagged by a boolean ``mask``
(``True`` = valid) and are ignored by every reduction here.

Example:
    >>> import torch
    >>> from torchrl_hcg.objectives.bounds import (
    ...     augmented_distance, likelihood, lipschitz_bound, hcg_next_value)
    >>> s, g = torch.zeros(1, 2), torch.zeros(1, 1)
    >>> nb_s, nb_g = torch.ones(1, 2, 2), torch.ones(1, 2, 1)
    >>> d = augmented_distance(s, g, nb_s, nb_g, state_weight=1.0)
    >>> mask = torch.tensor([[True, False]])
    >>> F = likelihood(torch.tensor([-1.0]), torch.tensor([[-3.0, 0.0]]), mask)
    >>> bound = lipschitz_bound(torch.tensor([[-2.0, 5.0]]), d, mask, lipschitz=1.0)
    >>> value, replaced = hcg_next_value(torch.tensor([-1.0]), F, bound,
    ...                                  mask.any(-1), eps2=1.0)
    >>> bool(replaced[0]), round(float(value[0]), 4)
    (True, -4.4142)
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "augmented_distance",
    "likelihood",
    "lipschitz_bound",
    "hcg_next_value",
]


def _check_finite_nonneg(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TypeError(f"{name} must be a float, got {type(value).__name__}.")
    if math.isnan(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative number, got {value}.")


def _check_pair(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape, got "
            f"{tuple(a.shape)} and {tuple(b.shape)}."
        )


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


def likelihood(q_self: Tensor, q_neighbours: Tensor, mask: Tensor) -> Tensor:
    """Likelihood of a state-action visitation (Eq. 4, proportionality constant 1).

    ``F = 1 / max_i |Q(s, g~, pi(s, g~)) - Q(s^i, g~^i, pi(s^i, g~^i))|`` over the
    valid neighbours ``i``. A query with no valid neighbour has nothing to compare
    against and gets ``F = +inf`` (treated as familiar); a maximal difference of 0
    also gives ``+inf``.

    Args:
        q_self: ``[B]`` critic value of the query with the policy's action.
        q_neighbours: ``[B, n]`` critic value of each neighbour with the policy's
            action at that neighbour.
        mask: ``[B, n]`` bool, ``True`` for valid neighbours.

    Returns:
        ``[B]`` likelihood scores in ``(0, +inf]``.

    Example:
        >>> import torch
        >>> likelihood(torch.tensor([1.0]), torch.tensor([[0.5, 3.0]]),
        ...            torch.tensor([[True, False]]))  # 1 / |1 - 0.5|
        tensor([2.])
    """
    _check_mask(mask, q_neighbours, "q_neighbours")
    if q_self.shape != q_neighbours.shape[:-1]:
        raise ValueError(
            f"q_self must be [B] matching q_neighbours [B, n], got q_self "
            f"{tuple(q_self.shape)} and q_neighbours {tuple(q_neighbours.shape)}."
        )
    diff = (q_self.unsqueeze(-1) - q_neighbours).abs()
    # Invalid slots contribute 0; with no valid slot the max is 0 and 1 / 0 = +inf.
    if diff.shape[-1] == 0:
        max_diff = diff.new_zeros(diff.shape[:-1])
    else:
        max_diff = diff.masked_fill(~mask, 0.0).amax(dim=-1)
    return torch.reciprocal(max_diff)


def lipschitz_bound(
    q_neighbour_actions: Tensor,
    distance: Tensor,
    mask: Tensor,
    lipschitz: float,
) -> Tensor:
    """Lipschitz lower bound from similar executed experiences (second case of Eq. 6).

    ``max_i [Q(s^i, g~^i, a^i) - L * d((s, g~), (s^i, g~^i))]`` over valid neighbours,
    ``-inf`` where there is none.

    Args:
        q_neighbour_actions: ``[B, n]`` critic value of each neighbour with the action
            ``a^i`` that was executed there.
        distance: ``[B, n]`` Eq. 3 distances from the query to each neighbour
            (may be ``+inf`` at invalid slots).
        mask: ``[B, n]`` bool, ``True`` for valid neighbours.
        lipschitz: the Lipschitz coefficient ``L >= 0``.

    Returns:
        ``[B]`` bound values.

    Example:
        >>> import torch
        >>> lipschitz_bound(torch.tensor([[-1.0, 0.0]]), torch.tensor([[0.5, 2.0]]),
        ...                 torch.tensor([[True, True]]), lipschitz=1.0)
        tensor([-1.5000])
    """
    _check_finite_nonneg("lipschitz", lipschitz)
    _check_mask(mask, q_neighbour_actions, "q_neighbour_actions")
    _check_pair("q_neighbour_actions", q_neighbour_actions, "distance", distance)
    values = q_neighbour_actions - lipschitz * distance
    values = values.masked_fill(~mask, -math.inf)
    if values.shape[-1] == 0:
        return values.new_full(values.shape[:-1], -math.inf)
    return values.amax(dim=-1)


BOUND_MODES = ("replace", "max")  # Eq. 6 as written | the bound may only raise the value


def check_bound_mode(mode: str, name: str = "mode") -> str:
    """``mode`` if it is one of :data:`BOUND_MODES`, else a ``ValueError`` naming it."""
    if mode not in BOUND_MODES:
        raise ValueError(f"{name} must be 'replace' (Eq. 6) or 'max', got {mode!r}.")
    return mode


def hcg_next_value(
    q_policy: Tensor,
    F: Tensor,
    bound: Tensor,
    has_neighbours: Tensor,
    eps2: float,
    mode: str = "replace",
) -> tuple[Tensor, Tensor]:
    """The modified next-state value of Eq. 6.

    Uses ``q_policy`` (the critic at the policy's action) where the visitation is
    familiar (``F > eps2``) or where no neighbour is available, and otherwise the
    Lipschitz ``bound`` (``mode="replace"``, Eq. 6 as written) or
    ``max(q_policy, bound)`` (``mode="max"``: the bound as a lower bound only, which can
    raise a pessimistic estimate but never lower one).

    Args:
        q_policy: ``[B]`` ``Q(s_{t+1}, g~, pi(s_{t+1}, g~))``.
        F: ``[B]`` likelihood scores from :func:`likelihood`.
        bound: ``[B]`` bounds from :func:`lipschitz_bound`.
        has_neighbours: ``[B]`` bool, whether the query has at least one valid
            neighbour (``mask.any(-1)``).
        eps2: the likelihood threshold ``eps2 >= 0``.
        mode: ``"replace"`` (Eq. 6) or ``"max"``.

    Returns:
        ``(value, replaced)``: ``value`` ``[B]`` the next-state value to bootstrap
        from, and ``replaced`` ``[B]`` bool, ``True`` where the bound was used.

    Example:
        >>> import torch
        >>> v, r = hcg_next_value(torch.tensor([-1.0, -1.0]), torch.tensor([0.5, 9.0]),
        ...                       torch.tensor([-3.0, -3.0]), torch.tensor([True, True]),
        ...                       eps2=1.0)
        >>> v, r
        (tensor([-3., -1.]), tensor([ True, False]))
        >>> hcg_next_value(torch.tensor([-1.0, -5.0]), torch.tensor([0.5, 0.5]),
        ...                torch.tensor([-3.0, -3.0]), torch.tensor([True, True]), eps2=1.0, mode="max")
        (tensor([-1., -3.]), tensor([False,  True]))
    """
    _check_finite_nonneg("eps2", eps2)
    for name, t in (("F", F), ("bound", bound), ("has_neighbours", has_neighbours)):
        if t.shape != q_policy.shape:
            raise ValueError(
                f"{name} must have the shape of q_policy {tuple(q_policy.shape)}, "
                f"got {tuple(t.shape)}."
            )
    if has_neighbours.dtype != torch.bool:
        raise TypeError(f"has_neighbours must be a bool tensor, got {has_neighbours.dtype}.")
    check_bound_mode(mode)
    replaced = (F <= eps2) & has_neighbours
    if mode == "max":
        replaced = replaced & (bound > q_policy)
    value = torch.where(replaced, bound, q_policy)
    return value, replaced


def _check_mask(mask: Tensor, ref: Tensor, ref_name: str) -> None:
    if mask.dtype != torch.bool:
        raise TypeError(f"mask must be a bool tensor, got {mask.dtype}.")
    if mask.shape != ref.shape or ref.dim() < 1:
        raise ValueError(
            f"mask must have the shape of {ref_name} [B, n], got mask "
            f"{tuple(mask.shape)} and {ref_name} {tuple(ref.shape)}."
        )
