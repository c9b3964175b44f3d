"""What a trained run's replay batches hold, and what HCG's bound and curriculum act on
in them (a run restored with :func:`~torchrl_hcg.trainers.run.load_run`): diagnostics for
``recipes/inspect_replay.py`` (any replay kind) and ``recipes/inspect_hcg.py``."""
from __future__ import annotations

import math
from typing import Any

import torch

from torchrl_hcg.data.curriculum import ClusterSkewedGMM
from torchrl_hcg.data.hcg_sampler import CANDIDATE_POOLS
from torchrl_hcg.data.her import _episode_shape

__all__ = ["batch_composition", "bound_by_motion", "curriculum_sources", "hcg_hook", "sir_effect", "sir_shift"]


def hcg_hook(trainer: Any) -> Any:
    """The trainer's :class:`~torchrl_hcg.trainers.HCGHook`.

    Raises:
        ValueError: if the run is not an HCG run (``replay.kind`` other than ``hcg``).
    """
    for hook in trainer.hooks:
        if hasattr(hook, "index") and hasattr(hook, "sampler"):
            return hook
    raise ValueError("this trainer has no HCG hook: inspect a run trained with replay.kind=hcg")


@torch.no_grad()
def bound_by_motion(trainer: Any, batches: int = 20, *, tol: float = 1e-3,
                    counterfactual: bool = False) -> dict[str, float]:
    """How often Eq. 6 replaces the bootstrap value, split by whether the transition moves
    its achieved goal (``|ag_{t+1} - ag_t| > tol``: in the Fetch object tasks, the object
    moves), over ``batches`` replay batches drawn as in training.

    ``counterfactual=True`` on a run trained with the bound off (``hcg.lower_bound=false``):
    what Eq. 6 would do to that run's targets with the bound on (the loss's ``use_bound``
    set for these calls and restored after), with its own ``bound_mode`` and thresholds.

    Returns the fractions ``moving`` (of transitions), ``replaced`` (of targets),
    ``replaced_moving`` and ``replaced_static`` (of the moving and of the other
    transitions), ``replaced_change`` (mean ``value - Q'(s', π'(s'))`` over replaced
    targets; ``nan`` if none), ``replaced_lowered`` (the share of replaced targets the
    bound lowers) and ``replaced_abs_change`` (mean ``|value - Q'(s', π'(s'))|``), with
    ``transitions`` the number drawn and ``counterfactual`` (1.0 or 0.0).
    """
    hook = hcg_hook(trainer)
    if hook.index.is_empty:
        raise ValueError("the HCG index is empty: restore the run with load_run(..., rebuild_index=True)")
    n = moving_n = replaced_n = replaced_moving = lowered = 0
    change = abs_change = 0.0
    was = trainer.loss.use_bound
    if counterfactual:
        trainer.loss.use_bound = True
    try:
        for _ in range(batches):
            td = trainer.replay_buffer.sample()
            terms = trainer.loss.bound_terms(td)
            moving = (td.get(("next", "achieved_goal")) - td.get("achieved_goal")).norm(dim=-1) > tol
            replaced = terms["replaced"]
            n += replaced.numel()
            moving_n += int(moving.sum())
            replaced_n += int(replaced.sum())
            replaced_moving += int((replaced & moving).sum())
            delta = (terms["value"] - terms["q_policy"])[replaced]
            change += float(delta.sum())
            abs_change += float(delta.abs().sum())
            lowered += int((delta < 0).sum())
    finally:
        trainer.loss.use_bound = was
    return {
        "transitions": float(n),
        "counterfactual": float(counterfactual),
        "moving": moving_n / n,
        "replaced": replaced_n / n,
        "replaced_moving": replaced_moving / moving_n if moving_n else math.nan,
        "replaced_static": (replaced_n - replaced_moving) / (n - moving_n) if n > moving_n else math.nan,
        "replaced_change": change / replaced_n if replaced_n else math.nan,
        "replaced_lowered": lowered / replaced_n if replaced_n else math.nan,
        "replaced_abs_change": abs_change / replaced_n if replaced_n else math.nan,
    }


def _relabel_reward_fn(trainer: Any) -> Any:
    transform = trainer.replay_buffer.transform
    for t in list(transform) if transform is not None else []:
        if callable(getattr(t, "reward_fn", None)):
            return t.reward_fn
    raise ValueError("the replay buffer has no relabelling transform with a reward_fn: pass reward_fn=")


def _composition(ag, ag_next, goal, mask, reward_fn, tol: float) -> dict[str, float]:
    """Sums (not means) of the composition statistics of one batch."""
    return {
        "relabelled": float(mask.sum()) if mask is not None else math.nan,
        "reward_zero": float((reward_fn(ag_next, goal) == 0).sum()),
        "met_before": float((reward_fn(ag, goal) == 0).sum()),
        "moving": float(((ag_next - ag).norm(dim=-1) > tol).sum()),
        "goal_distance": float((goal - ag).norm(dim=-1).sum()),
    }


@torch.no_grad()
def batch_composition(
    trainer: Any,
    batches: int = 20,
    *,
    tol: float = 1e-3,
    reward_fn: Any = None,
    reference: bool = False,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """What the training batches of any replay kind hold, over ``batches`` replay batches
    drawn as in training (relabelled, rewards recomputed), averaged over transitions.

    Returns ``relabelled`` (share trained on a hindsight goal: ``her_mask``), ``reward_zero``
    (share whose reward, recomputed with the env's reward function on the post-step
    achieved goal, is 0: the goal is met after the step), ``met_before`` (share whose goal
    the *pre-step* achieved goal already meets: nothing left to do), ``moving`` (the
    achieved goal moves by more than ``tol`` in the step: in the Fetch object tasks, the
    object is moved), ``goal_distance`` (mean ``|g − ag_t|``) and ``transitions``.

    With ``reference=True`` the batches are drawn instead by a plain
    :class:`~torchrl_hcg.data.HERSampler` (``future``, the run's ``replay_k``, ``generator``)
    from the same storage: what vanilla HER would train on from this run's buffer, the
    baseline the run's own sampler is compared with.

    The run's own draws advance its sampler as training would (a CHER sampler's
    ``learning_step``, HCG's histogram): call it on a restored run, not on one that is still
    to be trained. ``reward_fn`` (``(achieved, desired) -> reward``) defaults to the one
    the buffer's relabelling transform uses.
    """
    from torchrl_hcg.data.her import HERSampler

    if reward_fn is None:
        reward_fn = _relabel_reward_fn(trainer)
    rb = trainer.replay_buffer
    her = None
    if reference:
        her = HERSampler("future", getattr(rb.sampler, "replay_k", 4.0), generator=generator)
    n = 0
    sums = dict.fromkeys(("relabelled", "reward_zero", "met_before", "moving", "goal_distance"), 0.0)
    for _ in range(batches):
        if her is None:
            td = rb.sample()
        else:
            # the reference draw goes through the buffer's own relabelling transform,
            # which reads the hindsight goals and mask from the batch
            index, info = her.sample(rb.storage, rb.batch_size)
            td = rb.transform(rb.storage.get(index).update(info))
        ag, ag_next = td.get("achieved_goal"), td.get(("next", "achieved_goal"))
        goal, mask = td.get("desired_goal"), td.get("her_mask", None)
        for key, value in _composition(ag, ag_next, goal, mask, reward_fn, tol).items():
            sums[key] += value
        n += ag.shape[0]
    return {**{key: value / n for key, value in sums.items()}, "transitions": float(n)}


def _entropy(p: torch.Tensor) -> float:
    p = p[p > 0]
    return float(-(p * p.log()).sum())


@torch.no_grad()
def curriculum_sources(
    trainer: Any, *, points: int = 4096, batches: int = 40, generator: torch.Generator | None = None
) -> dict[str, dict[str, float]]:
    """Where the skew of Eq. 8 puts its mass, with ``p_ve`` taken as the run does (valid
    indexed experiences, under original *and* hindsight goals, ``hcg.hindsight_fraction``)
    and from the hindsight-goal points only.

    ``p_he`` is counted from ``batches`` replay batches drawn as in training (the
    sampler's histogram is restored afterwards). Each variant runs one
    :meth:`~torchrl_hcg.data.ClusterSkewedGMM.update` with the run's ``α`` on ``points``
    indexed experiences kept by ``F > ε2`` (Eq. 4), as
    :meth:`~torchrl_hcg.trainers.HCGHook.update_curriculum` does. Reported per variant:
    entropies (nats) of ``p_ve``, ``p_he`` and ``p_skewed`` with ``max_entropy = log K``,
    and the mass each puts on clusters that hold more than 90 % original-goal points
    (``*_on_original``): goals a hindsight draw from the episode's future cannot reach.
    """
    hook = hcg_hook(trainer)
    index, sampler = hook.index, hook.sampler
    if sampler is None:
        raise ValueError("this HCG run has the curriculum off (hcg.curriculum=false)")
    if index.is_empty:
        raise ValueError("the HCG index is empty: restore the run with load_run(..., rebuild_index=True)")
    m, k = index.num_points, index.index.num_clusters
    clusters = index.index.cluster_of_points
    original = ~index.is_hindsight
    pick = torch.randperm(m, generator=generator)[: min(points, m)]
    valid = trainer.loss.validity(index.index.payload[pick], exclude=pick)

    saved = sampler.hindsight_counts
    sampler.reset_hindsight_counts()
    for _ in range(batches):
        trainer.replay_buffer.sample()
    he_counts = sampler.hindsight_counts
    sampler.hindsight_counts = saved
    sampled = torch.repeat_interleave(torch.arange(k), he_counts)

    share = torch.bincount(clusters[original], minlength=k) / torch.bincount(clusters, minlength=k).clamp_min(1)
    on_original = share > 0.9
    out = {}
    for name, sel in (("all_points", pick[valid]), ("hindsight_points", pick[valid & ~original[pick]])):
        if sel.numel() == 0:
            continue
        gmm = ClusterSkewedGMM(alpha=sampler.curriculum.alpha, he_smoothing=sampler.curriculum.he_smoothing)
        gmm.update(index.index.payload["goal_feature"][sel].float(), clusters[sel], sampled, k)
        dists = {"p_ve": gmm.p_ve, "p_he": gmm.p_he, "p_skewed": gmm.cluster_weights}
        out[name] = {
            "points": float(sel.numel()),
            **{f"entropy_{key}": _entropy(p.double()) for key, p in dists.items()},
            "max_entropy": math.log(k),
            **{f"{key}_on_original": float(p[on_original].sum()) for key, p in dists.items()},
        }
    out["index"] = {"clusters": float(k), "original_clusters": float(on_original.sum()),
                    "valid_fraction": float(valid.float().mean())}
    return out


def sir_shift(cand: torch.Tensor, logw: torch.Tensor, prior: torch.Tensor) -> dict[str, torch.Tensor]:
    """How far a SIR draw over candidates moves from the draw under ``prior`` alone, per row.

    ``cand`` ``[B, C, G]`` are the candidate goals, ``logw`` ``[B, C]`` the draw's log weights
    and ``prior`` ``[C]`` the log weights of the reference draw (a flat curriculum). Candidates
    that are the same goal are merged first, so that a row whose candidates are all one goal
    moves nothing whatever its weights. Returns per row: ``shift``, the total variation
    distance between the two distributions over distinct goals; ``static``, whether all
    candidates are one goal; ``ess``, the effective number of candidates ``1 / sum w^2`` of
    the draw; ``max_weight``.

    Examples:
        >>> import math, torch
        >>> cand = torch.tensor([[[0.], [0.], [1.], [2.]]])  # goals a, a, b, c
        >>> out = sir_shift(cand, torch.tensor([[math.log(2), 0., 0., 0.]]), torch.zeros(4))
        >>> round(float(out["shift"]), 4)  # a: 3/5 against 1/2, b and c: 1/5 against 1/4
        0.1
    """
    w = torch.softmax(logw.double(), -1)
    w0 = torch.softmax(prior.double(), -1).expand_as(w)
    same = (cand.unsqueeze(2) == cand.unsqueeze(1)).all(-1).double()  # [B, C, C]
    group_w = (same @ w.unsqueeze(-1)).squeeze(-1)  # each column: the mass of its goal
    group_w0 = (same @ w0.unsqueeze(-1)).squeeze(-1)
    size = same.sum(-1)  # each goal appears size times among the columns
    static = (size == cand.shape[1]).all(-1)
    return {
        "shift": (0.5 * ((group_w - group_w0).abs() / size).sum(-1)).masked_fill(static, 0.0),
        "static": static,
        "ess": 1.0 / (w**2).sum(-1),
        "max_weight": w.amax(-1),
    }


@torch.no_grad()
def sir_effect(
    trainer: Any, transitions: int = 20_000, *, candidate_pool: str | None = None,
    generator: torch.Generator | None = None,
) -> dict[str, Any]:
    """How much the curriculum's SIR draw (Eq. 8, :meth:`~torchrl_hcg.data.HCGSampler.candidates`)
    changes the goals of a run's replay batches, against the same draw with a flat curriculum
    (HER ``future`` for ``hcg.candidate_pool=future``; HER's keep-or-relabel odds over the
    pool for ``pool``).

    ``transitions`` uniform transitions of the buffer (drawn with ``generator``) get their
    candidates and weights as :meth:`~torchrl_hcg.data.HCGSampler.sample` computes them; the
    sampler's generator is restored afterwards. Reported: ``static_rows``, the share of
    transitions whose candidates are all one goal (in the Fetch object tasks: the object does
    not move in the rest of the episode), where no weighting can change the goal;
    ``ess`` (of ``candidates``) and ``max_weight``, means over the other rows; ``shift``, the
    mean total variation distance between the curriculum's and the flat draw over distinct
    goals (:func:`sir_shift`; 0 = HER's goals, 1 = disjoint), over all rows and over the
    others (``shift_moving``); ``batch_shift``: ``shift`` times the share of batch rows the
    draw applies to (the relabelled ones under ``future``, every row under ``pool``).
    ``candidate_pool`` (``"future"`` or ``"pool"``) evaluates the draw over that pool instead
    of the run's, with the same buffer and curriculum (the sampler is left as it was).

    Raises:
        ValueError: if the run is not HCG, has the curriculum off, or has not fitted it yet,
            for an unknown ``candidate_pool``, or for ``transitions < 1``.
    """
    if isinstance(transitions, bool) or not isinstance(transitions, int) or transitions < 1:
        raise ValueError(f"transitions (--sir-transitions) must be an int >= 1, got {transitions!r}")
    sampler = hcg_hook(trainer).sampler
    if sampler is None or not sampler.use_curriculum:
        raise ValueError("this HCG run has the curriculum off (hcg.curriculum=false)")
    if not sampler.curriculum.is_fitted:
        raise ValueError("the curriculum is not fitted yet: inspect a run past its first curriculum update")
    storage = trainer.replay_buffer.storage
    num_episodes, horizon = _episode_shape(storage)
    ep = torch.randint(num_episodes, (transitions,), generator=generator)
    t = torch.randint(horizon, (transitions,), generator=generator)
    run_pool = sampler.candidate_pool
    pool = run_pool if candidate_pool is None else candidate_pool
    if pool not in CANDIDATE_POOLS:
        raise ValueError(f"candidate_pool must be one of {CANDIDATE_POOLS}, got {candidate_pool!r}.")
    rng = sampler._generator()
    state = rng.get_state() if rng is not None else torch.get_rng_state()
    sampler.candidate_pool = pool
    try:
        cand, logw = sampler.candidates(storage, ep, t, num_episodes, horizon)
        prior = sampler.prior_log_weights(cand.shape[1])
    finally:  # the run's sampler and draws go on as if it had not been inspected
        sampler.candidate_pool = run_pool
        if rng is not None:
            rng.set_state(state)
        else:
            torch.set_rng_state(state)
    out = sir_shift(cand.cpu(), logw.cpu(), prior)
    moving = ~out["static"]

    def mean(x: torch.Tensor) -> float:
        return float(x.double().mean()) if x.numel() else float("nan")

    applies = 1.0 if pool == "pool" else sampler.relabel_prob
    return {
        "candidate_pool": pool,
        "transitions": float(transitions),
        "candidates": float(cand.shape[1]),
        "static_rows": mean(out["static"]),
        "ess": mean(out["ess"][moving]),
        "max_weight": mean(out["max_weight"][moving]),
        "shift": mean(out["shift"]),
        "shift_moving": mean(out["shift"][moving]),
        "batch_shift": applies * mean(out["shift"]),
    }
