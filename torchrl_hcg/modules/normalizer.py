"""Running mean/std normalisation with the clips of baselines HER."""
from __future__ import annotations

import torch
from torch import nn


class RunningNormalizer(nn.Module):
    """Normalises inputs by running mean and standard deviation, as baselines' ``Normalizer``.

    ``forward(x) = clip((clip(x, ±clip_input) - mean) / std, ±clip_range)`` with
    ``std = sqrt(max(eps², E[x²] - mean²))``. :meth:`update` accumulates sums of
    (input-clipped) samples in float64 and refreshes ``mean``/``std`` in place, so every
    holder of these buffers (target networks, collector copies) sees the new values.

    Args:
        size: feature dimension.
        eps: lower bound of the std (baselines 0.01).
        clip_range: clip of the normalised output (baselines 5).
        clip_input: clip of raw inputs before normalising and before the statistics
            (baselines ``clip_obs`` 200).

    Examples:
        >>> import torch
        >>> norm = RunningNormalizer(2)
        >>> norm.update(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
        >>> norm.mean, norm.std
        (tensor([ 1., 20.]), tensor([ 1., 10.]))
        >>> norm(torch.tensor([[3.0, 20.0]]))
        tensor([[2., 0.]])
    """

    def __init__(self, size: int, eps: float = 0.01, clip_range: float = 5.0, clip_input: float = 200.0) -> None:
        super().__init__()
        if size <= 0:
            raise ValueError(f"size must be positive, got {size}.")
        self.size = size
        self.eps = eps
        self.clip_range = clip_range
        self.clip_input = clip_input
        self.register_buffer("sum", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("sumsq", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.size:
            raise ValueError(f"RunningNormalizer of size {self.size} got input with last dim {x.shape[-1]}.")
        x = x.detach().reshape(-1, self.size).to(torch.float64).clamp(-self.clip_input, self.clip_input)
        self.sum.add_(x.sum(0))
        self.sumsq.add_(x.square().sum(0))
        self.count.add_(x.shape[0])
        mean = self.sum / self.count.clamp_min(1)
        var = (self.sumsq / self.count.clamp_min(1) - mean.square()).clamp_min(self.eps**2)
        self.mean.copy_(mean.to(self.mean.dtype))
        self.std.copy_(var.sqrt().to(self.std.dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(-self.clip_input, self.clip_input)
        return ((x - self.mean) / self.std).clamp(-self.clip_range, self.clip_range)

    def extra_repr(self) -> str:
        return f"size={self.size}, eps={self.eps}, clip_range={self.clip_range}, clip_input={self.clip_input}"
