"""What HCG's bound and curriculum act on in a trained run (a run restored with
:func:`~torchrl_hcg.trainers.run.load_run`): diagnostics for ``recipes/inspect_hcg.py``."""
from __future__ import annotations

import math
from typing import Any

import torch

from torchrl_hcg.data.curriculum import ClusterSkewedGMM

__all__ = ["bound_by_motion", "curriculum_sources", "hcg_hook"]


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
def bound_by_motion(trainer: Any, batches: int = 20, *, tol: float = 1e-3) -> dict[str, float]:
    """How often Eq. 6 replaces the bootstrap value, split by whether the transition moves
    its achieved goal (``|ag_{t+1} - ag_t| > tol``: in the Fetch object tasks, the object
    moves), over ``batches`` replay batches drawn as in training.

    Returns the fractions ``moving`` (of transitions), ``replaced`` (of targets),
    ``replaced_moving`` and ``replaced_static`` (of the moving and of the other
    transitions), and ``replaced_change`` (mean ``value - Q'(s', π'(s'))`` over replaced
    targets; ``nan`` if none), with ``transitions`` the number drawn.
    """
    hook = hcg_hook(trainer)
    if hook.index.is_empty:
        raise ValueError("the HCG index is empty: restore the run with load_run(..., rebuild_index=True)")
    n = moving_n = replaced_n = replaced_moving = 0
    change = 0.0
    for _ in range(batches):
        td = trainer.replay_buffer.sample()
        terms = trainer.loss.bound_terms(td)
        moving = (td.get(("next", "achieved_goal")) - td.get("achieved_goal")).norm(dim=-1) > tol
        replaced = terms["replaced"]
        n += replaced.numel()
        moving_n += int(moving.sum())
        replaced_n += int(replaced.sum())
        replaced_moving += int((replaced & moving).sum())
        change += float((terms["value"] - terms["q_policy"])[replaced].sum())
    return {
        "transitions": float(n),
        "moving": moving_n / n,
        "replaced": replaced_n / n,
        "replaced_moving": replaced_moving / moving_n if moving_n else math.nan,
        "replaced_static": (replaced_n - replaced_moving) / (n - moving_n) if n > moving_n else math.nan,
        "replaced_change": change / replaced_n if replaced_n else math.nan,
    }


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
