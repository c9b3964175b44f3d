"""The HCG neighbour search of a batch's next states as a TorchRL replay-buffer transform."""
from __future__ import annotations

from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.envs.transforms import Transform

from torchrl_hcg.data.replay_index import ReplayNeighbourIndex


class NeighbourQuery(Transform):
    """Writes the index neighbours of each sampled transition's next state ``(s_{t+1}, g̃)``
    into the batch, for :class:`~torchrl_hcg.objectives.value.HCGValueEstimator` to read.

    Eq. 6 needs the neighbours of every next state of a batch. The estimator searches for
    them itself when the batch does not carry them; with this transform at the end of a
    replay buffer's transforms (after :class:`~torchrl_hcg.data.RelativeGoal`, whose
    relative goal the search reads) the search runs when the batch is sampled instead:

    * in one FAISS call for a block of several gradient steps' batches
      (``rb.sample(k * batch_size)``, the trainer's ``optim.sample_block``), which costs
      less per query than ``k`` calls;
    * in the sampling thread of ``TensorDictReplayBuffer(prefetch=N)``, beside the update.

    The result is the tensordict of
    :meth:`ReplayNeighbourIndex.stamped_query <torchrl_hcg.data.ReplayNeighbourIndex.stamped_query>`
    at ``(in_key, out_key)``: ``index``, ``distance``, ``mask`` ``[B, n]`` and the index build
    and normaliser statistics it was made with. The estimator uses it only while they are
    still the index's (:meth:`~torchrl_hcg.data.ReplayNeighbourIndex.is_current`), and
    searches again otherwise (a batch prefetched before an index rebuild or a normaliser
    update), so its targets never depend on when the batch was drawn.

    Args:
        index: the :class:`~torchrl_hcg.data.ReplayNeighbourIndex` the loss uses.

    Keyword Args:
        in_key: the sub-tensordict of next states (``"next"``).
        out_key: where the result goes under ``in_key``: the estimator's ``neighbours`` key
            (``set_keys(neighbours=...)``), ``"neighbours"`` by default.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import NeighbourIndex, ReplayNeighbourIndex, make_episode_buffer
        >>> from torchrl_hcg.modules import GoalNormalizer
        >>> T = 10
        >>> ep = TensorDict({"observation": torch.randn(4, T, 3), "desired_goal": torch.zeros(4, T, 2),
        ...     "achieved_goal": torch.randn(4, T, 2), "action": torch.zeros(4, T, 2),
        ...     "next": {"observation": torch.randn(4, T, 3), "desired_goal": torch.zeros(4, T, 2),
        ...              "achieved_goal": torch.randn(4, T, 2)}}, [4, T])
        >>> index = ReplayNeighbourIndex(GoalNormalizer(3, 2), NeighbourIndex(num_clusters=4, radius=10.0))
        >>> rb = make_episode_buffer(capacity=100, horizon=T, batch_size=6)
        >>> _ = rb.extend(ep)
        >>> index.rebuild(rb)
        >>> _ = rb.append_transform(NeighbourQuery(index))
        >>> batch = rb.sample()
        >>> batch["next", "neighbours", "index"].shape, index.is_current(batch["next", "neighbours"])
        (torch.Size([6, 8]), True)
    """

    def __init__(
        self,
        index: ReplayNeighbourIndex,
        *,
        in_key: NestedKey = "next",
        out_key: NestedKey = "neighbours",
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[unravel_key((in_key, out_key))])
        self.index = index
        self.in_key = unravel_key(in_key)
        self.out_key = unravel_key(out_key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict.get(self.in_key, None)
        if nxt is None:
            raise KeyError(f"NeighbourQuery needs the next states at {self.in_key!r}; found "
                           f"{list(tensordict.keys())}.")
        tensordict.set(unravel_key((self.in_key, self.out_key)), self.index.stamped_query(nxt))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:  # a replay-buffer transform only
        return self.forward(next_tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:  # extend stores what it is given
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_key={self.in_key!r}, out_key={self.out_key!r})"
