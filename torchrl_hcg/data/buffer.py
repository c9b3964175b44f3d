"""Factory for the episode replay buffer every HER-style sampler works on."""
from __future__ import annotations

from pathlib import Path

import torch
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs.transforms import Transform


def make_episode_buffer(
    capacity: int,
    horizon: int,
    *,
    sampler: Sampler | None = None,
    transform: Transform | None = None,
    batch_size: int | None = None,
    storage: str = "tensor",
    scratch_dir: str | Path | None = None,
    generator: torch.Generator | None = None,
    device: str | torch.device = "cpu",
) -> TensorDictReplayBuffer:
    """A stock :class:`~torchrl.data.TensorDictReplayBuffer` whose rows are whole episodes.

    The storage has two batch dimensions ``[capacity // horizon, horizon]`` and the buffer
    extends along the first one (``dim_extend=0``): ``rb.extend(episodes)`` with
    ``episodes.shape == [n, horizon]`` writes ``n`` rows, and at capacity the round-robin
    writer overwrites whole old episodes.

    Args:
        capacity: number of transitions (as baselines' ``buffer_size``); rounded down to
            whole episodes.
        horizon: episode length ``T``.

    Keyword Args:
        sampler: e.g. :class:`~torchrl_hcg.data.HERSampler` (default: uniform over rows and steps).
        transform: sample-time transform, e.g. ``Compose(HERRelabel(...), RelativeGoal())``.
        batch_size: default sample size.
        storage: ``"tensor"`` (RAM) or ``"memmap"`` (files under ``scratch_dir``).
        generator: the buffer's generator; seeded, it makes sampling deterministic.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rb = make_episode_buffer(capacity=10, horizon=5, batch_size=3)
        >>> for i in range(3):
        ...     _ = rb.extend(TensorDict({"x": torch.full((1, 5), float(i))}, [1, 5]))
        >>> rb.storage.shape  # the oldest episode (0) was overwritten by episode 2
        torch.Size([2, 5])
    """
    for name, value in (("capacity", capacity), ("horizon", horizon)):
        if not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name} must be a positive int, got {value!r}.")
    if capacity < horizon:
        raise ValueError(f"capacity ({capacity}) must hold at least one episode of horizon {horizon}.")
    if batch_size is not None and batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}.")
    max_size = (capacity // horizon) * horizon
    if storage == "tensor":
        store = LazyTensorStorage(max_size, ndim=2, device=device)
    elif storage == "memmap":
        store = LazyMemmapStorage(max_size, ndim=2, scratch_dir=scratch_dir, device=device)
    else:
        raise ValueError(f"storage must be 'tensor' or 'memmap', got {storage!r}.")
    kwargs = {}
    if sampler is not None:
        kwargs["sampler"] = sampler
    if transform is not None:
        kwargs["transform"] = transform
    return TensorDictReplayBuffer(
        storage=store, batch_size=batch_size, dim_extend=0, generator=generator, **kwargs
    )
