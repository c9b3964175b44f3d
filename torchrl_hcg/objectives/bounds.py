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

# Eq. 3 lives in the neutral torchrl_hcg.functional (data/ uses it too); re-exported here
from torchrl_hcg.functional import _check_finite_nonneg, augmented_distance

__all__ = [
    "augmented_distance",
    "likelihood",
    "lipschitz_bound",
    "hcg_next_value",
    "lipschitz_violation",
    "unfamiliar",
    "tied_eps2",
]


def _check_pair(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape, got "
            f"{tuple(a.shape)} and {tuple(b.shape)}."
        )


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


def lipschitz_violation(
    q_self: Tensor, q_neighbours: Tensor, distance: Tensor, mask: Tensor, lipschitz: float
) -> Tensor:
    """How far the neighbours' values break Eq. 5: ``max_i (|Q(x) - Q(x^i)| - L * d(x, x^i))``
    over the valid neighbours ``i`` (``-inf`` where there is none).

    Eq. 5 says a value function that is ``L``-Lipschitz in the augmented state satisfies
    ``|Q(x) - Q(x^i)| <= L * d(x, x^i)``; a positive violation means the critic's values
    around ``x`` disagree more than the bound allows at the neighbours' actual distances,
    the calibrated reading of "unfamiliar" (``familiarity="lipschitz"``). Eq. 6 as written
    instead flags ``F <= eps2``, i.e. ``max_i |Q(x) - Q(x^i)| >= 1 / eps2`` whatever the
    distances: with ``eps2 = 1`` a difference of 1 is flagged although ``L * eps1 = 5`` is allowed.

    Args:
        q_self: ``[B]`` ``Q(x, pi(x))``.
        q_neighbours: ``[B, n]`` ``Q(x^i, pi(x^i))``.
        distance: ``[B, n]`` Eq. 3 distances ``d(x, x^i)``.
        mask: ``[B, n]`` bool, ``True`` for valid neighbours.
        lipschitz: ``L >= 0``.

    Example:
        >>> import torch
        >>> # |0 - (-3)| - 2 * 1 = 1 (broken);  |0 - (-1)| - 2 * 1 = -1 (within the bound)
        >>> lipschitz_violation(torch.tensor([0.0, 0.0]), torch.tensor([[-3.0], [-1.0]]),
        ...                     torch.tensor([[1.0], [1.0]]), torch.tensor([[True], [True]]), lipschitz=2.0)
        tensor([ 1., -1.])
    """
    _check_finite_nonneg("lipschitz", lipschitz)
    _check_mask(mask, q_neighbours, "q_neighbours")
    _check_pair("q_neighbours", q_neighbours, "distance", distance)
    if q_self.shape != q_neighbours.shape[:-1]:
        raise ValueError(
            f"q_self must be [B] matching q_neighbours [B, n], got q_self "
            f"{tuple(q_self.shape)} and q_neighbours {tuple(q_neighbours.shape)}."
        )
    excess = (q_self.unsqueeze(-1) - q_neighbours).abs() - lipschitz * distance
    excess = excess.masked_fill(~mask, -math.inf)
    if excess.shape[-1] == 0:
        return excess.new_full(excess.shape[:-1], -math.inf)
    return excess.amax(dim=-1)


#: ``familiarity``: when a next state counts as unfamiliar (Eq. 6's first case fails)
def tied_eps2(lipschitz: float, radius: float) -> float:
    """ε2 of Eq. 6 tied to Eq. 5: ``1 / (L·ε1)``. With F = 1 / max_i |Q'(x) − Q'(x_i)| a state
    is then unfamiliar when some neighbour's value differs by at least L·ε1, more than Eq. 5
    allows any neighbour inside the radius ε1 (the default of :class:`HCGValueEstimator`,
    ``HCGDDPGLoss`` and the recipe's ``hcg.eps2=null``).

    Raises:
        ValueError: for ``L·ε1 = 0`` (no finite ε2: give ``eps2``).

    Examples:
        >>> tied_eps2(5.0, 1.0)
        0.2
        >>> tied_eps2(5.0, float("inf"))
        0.0
    """
    span = float(lipschitz) * float(radius)
    if span == 0 or math.isnan(span):
        raise ValueError(f"eps2 tied to 1/(L*eps1) is undefined for L={lipschitz} and eps1={radius}; give eps2.")
    return 1.0 / span


FAMILIARITY_RULES = ("threshold", "lipschitz")  # F <= eps2 (Eq. 6 as written) | Eq. 5 broken


def unfamiliar(
    F: Tensor,
    violation: Tensor,
    num_neighbours: Tensor,
    *,
    rule: str = "threshold",
    eps2: float = 1.0,
    min_neighbours: int = 1,
) -> Tensor:
    """``[B]`` bool: where the bound of Eq. 6 applies.

    A state needs at least ``min_neighbours`` valid neighbours (a max over one or two
    executed actions is a loose bound), and then is unfamiliar by ``rule``:
    ``"threshold"``: ``F <= eps2`` (Eq. 6 as written); ``"lipschitz"``: the neighbours' values
    break Eq. 5 (:func:`lipschitz_violation` ``> 0``).

    Example:
        >>> import torch
        >>> F, viol, n = torch.tensor([0.5, 0.5, 9.0]), torch.tensor([-1.0, 2.0, 2.0]), torch.tensor([3, 3, 1])
        >>> unfamiliar(F, viol, n, rule="threshold", eps2=1.0)
        tensor([ True,  True, False])
        >>> unfamiliar(F, viol, n, rule="lipschitz", min_neighbours=2)
        tensor([False,  True, False])
    """
    if rule not in FAMILIARITY_RULES:
        raise ValueError(f"familiarity must be one of {list(FAMILIARITY_RULES)}, got {rule!r}.")
    if not isinstance(min_neighbours, int) or min_neighbours < 1:
        raise ValueError(f"min_neighbours must be an integer >= 1, got {min_neighbours!r}.")
    _check_finite_nonneg("eps2", eps2)
    enough = num_neighbours >= min_neighbours
    flagged = F <= eps2 if rule == "threshold" else violation > 0
    return enough & flagged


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
    *,
    unfamiliar_mask: Tensor | None = None,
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
        unfamiliar_mask: ``[B]`` bool from :func:`unfamiliar` (another familiarity rule or a
            minimum neighbour count); ``None`` uses ``(F <= eps2) & has_neighbours``.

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
    if unfamiliar_mask is None:
        replaced = (F <= eps2) & has_neighbours
    else:
        if unfamiliar_mask.shape != q_policy.shape or unfamiliar_mask.dtype != torch.bool:
            raise ValueError(f"unfamiliar_mask must be a bool tensor of shape {tuple(q_policy.shape)}.")
        replaced = unfamiliar_mask & has_neighbours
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
