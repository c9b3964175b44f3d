"""The replay-buffer transform that applies hindsight goals drawn by a HER-style sampler."""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torchrl.envs.transforms import Transform

from torchrl_hcg.data.her import HERSampler

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class HERRelabel(Transform):
    """Writes hindsight goals into a sampled batch and recomputes its sparse reward.

    Where the relabelling mask is set, ``desired_goal`` and ``("next", "desired_goal")``
    are replaced by the hindsight goal and ``("next", "reward")`` is recomputed with the
    vectorised ``reward_fn(achieved_goal, desired_goal)`` on the post-step achieved goal.
    Put any transform that derives something from the goal (e.g.
    :class:`~torchrl_hcg.data.RelativeGoal`) *after* this one so it is never stale.

    The goals come from the batch itself when it holds ``goal_key``/``mask_key`` (e.g.
    ``HERRelabel(...)(rb.sample())``) and otherwise from the bound sampler's
    :attr:`~torchrl_hcg.data.HERSampler.last_draw`: a stock
    :class:`~torchrl.data.TensorDictReplayBuffer` runs its transform *before* it writes
    the sampler's ``info`` into the batch, so the transform reads the draw of the sampler
    it is bound to. That hand-over is per thread (TorchRL runs sampler and transform of one
    ``_sample`` call in one thread), so it stays correct under ``prefetch=N``. Each draw is
    consumed once.

    On ``extend`` (the inverse pass) it checks that every written row is one episode
    (no ``done`` before the last step), at a cost of O(new steps).

    Args:
        reward_fn: vectorised reward, ``(achieved [..., G], desired [..., G]) -> [..., 1]``.
        sampler: the HER-style sampler whose draws this transform applies.

    Keyword Args:
        desired_goal_key, achieved_goal_key, reward_key, goal_key, mask_key, done_key:
            the keys read and written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import HERRelabel, HERSampler, make_episode_buffer
        >>> from torchrl_hcg.envs import PointMassReward
        >>> sampler = HERSampler("future", replay_k=4)
        >>> rb = make_episode_buffer(capacity=100, horizon=5, sampler=sampler, batch_size=16,
        ...     transform=HERRelabel(PointMassReward(0.05), sampler=sampler))
        >>> ag = torch.rand(4, 5, 2)
        >>> _ = rb.extend(TensorDict({"desired_goal": torch.ones(4, 5, 2),
        ...     "next": {"achieved_goal": ag, "desired_goal": torch.ones(4, 5, 2),
        ...              "reward": -torch.ones(4, 5, 1), "done": torch.zeros(4, 5, 1, dtype=torch.bool)}}, [4, 5]))
        >>> batch = rb.sample()
        >>> bool((batch["desired_goal"] == batch["next", "desired_goal"]).all())
        True
    """

    def __init__(
        self,
        reward_fn: RewardFn,
        sampler: HERSampler | None = None,
        *,
        desired_goal_key: NestedKey = "desired_goal",
        achieved_goal_key: NestedKey = ("next", "achieved_goal"),
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = ("next", "done"),
        goal_key: str | None = None,
        mask_key: str | None = None,
    ) -> None:
        if not callable(reward_fn):
            raise TypeError(f"reward_fn must be callable, got {type(reward_fn).__name__}.")
        next_desired_goal_key = unravel_key(("next", desired_goal_key))
        goal_key = goal_key or (sampler.goal_key if sampler is not None else "her_goal")
        mask_key = mask_key or (sampler.mask_key if sampler is not None else "her_mask")
        # reads the goal and the post-step achieved goal (the hindsight goals and mask come from
        # the batch's goal_key/mask_key or the sampler's draw); writes both goals, reward and mask
        super().__init__(
            in_keys=[desired_goal_key, achieved_goal_key],
            out_keys=[desired_goal_key, next_desired_goal_key, reward_key, mask_key],
        )
        self.reward_fn = reward_fn
        self.sampler = sampler
        self.desired_goal_key = desired_goal_key
        self.next_desired_goal_key = next_desired_goal_key
        self.achieved_goal_key = achieved_goal_key
        self.reward_key = reward_key
        self.done_key = done_key
        self.goal_key = goal_key
        self.mask_key = mask_key

    def _draw(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        goals = tensordict.get(self.goal_key, None)
        mask = tensordict.get(self.mask_key, None)
        if goals is not None and mask is not None:
            return goals, mask
        draw = self.sampler.pop_draw() if self.sampler is not None else None
        if draw is None:
            raise RuntimeError(
                f"HERRelabel found no hindsight goals: the batch has no {self.goal_key!r}/"
                f"{self.mask_key!r} keys and no fresh sampler draw. Bind the transform to the "
                f"buffer's sampler (HERRelabel(reward_fn, sampler=sampler)) or call it on a "
                f"batch returned by rb.sample()."
            )
        return draw[self.goal_key], draw[self.mask_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        goals, mask = self._draw(tensordict)
        if mask.shape != tensordict.shape:
            raise ValueError(
                f"Hindsight mask of shape {tuple(mask.shape)} does not match the batch shape "
                f"{tuple(tensordict.shape)} (was the batch modified between sampling and relabelling?)."
            )
        desired = tensordict.get(self.desired_goal_key)
        if goals.shape != desired.shape:
            raise ValueError(
                f"Hindsight goals of shape {tuple(goals.shape)} do not match {self.desired_goal_key!r} "
                f"of shape {tuple(desired.shape)}."
            )
        # the draw's mask may come from a cpu generator while the batch lives on the storage's device
        mask = mask.to(desired.device)
        goal = torch.where(mask.unsqueeze(-1), goals.to(desired.device, desired.dtype), desired)
        tensordict.set(self.desired_goal_key, goal)
        tensordict.set(self.next_desired_goal_key, goal)
        reward = self.reward_fn(tensordict.get(self.achieved_goal_key), goal)
        old = tensordict.get(self.reward_key, None)
        if old is not None:
            reward = reward.to(old.dtype).reshape(old.shape)
        tensordict.set(self.reward_key, reward)
        tensordict.set(self.mask_key, mask)
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim != 2:
            raise ValueError(
                f"An episode buffer stores whole episodes as rows: expected data of shape "
                f"[num_episodes, T], got {tuple(tensordict.shape)}."
            )
        done = tensordict.get(self.done_key, None)
        if done is not None and done.shape[1] > 1 and bool(done[:, :-1].any()):
            rows = done[:, :-1].reshape(done.shape[0], -1).any(-1).nonzero().squeeze(-1).tolist()
            raise ValueError(
                f"Rows {rows} are not single episodes: {self.done_key!r} is set before the last step. "
                f"Write episodes of the fixed horizon T as rows of shape [n, T]."
            )
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(reward_fn={self.reward_fn!r}, sampler={self.sampler!r})"
