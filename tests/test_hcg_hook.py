"""tests for torchrl_hcg.trainers.hcg (HCGHook) and the hcg replay kind, including learning"""
import pytest
import torch

from torchrl_hcg.data import HCGSampler, HERSampler
from torchrl_hcg.objectives import HCGDDPGLoss
from torchrl_hcg.trainers import build_trainer
from torchrl_hcg.trainers.hcg import HCGHook

EASY = {"tolerance": 0.1, "action_scale": 0.2, "max_episode_steps": 20}


def _cfg(hcg=None, **trainer):
    return {
        "seed": 0,
        "env": {"name": "PointMassGoal-v0", "kwargs": EASY},
        "replay": {"kind": "hcg", "size": 20_000},
        "model": {"hidden": [64, 64]},
        "optim": {"action_l2": 0.0},  # see tests/test_trainer.py
        "hcg": {"rebuild_every": 10, "curriculum_every": 5, "num_clusters": 16, **(hcg or {})},
        "trainer": {"epochs": 5, "cycles_per_epoch": 10, "updates_per_cycle": 40, "batch_size": 256,
                    "test_episodes": 20, **trainer},
    }


@pytest.mark.slow
@pytest.mark.parametrize("sample_block", [False, True])
def test_hcg_learns_point_mass_and_reports_diagnostics(sample_block):
    # eps2 = 1 (the default before the tied 1/(L*eps1) = 0.2, which on this 25-step task never
    # fires): the bound replaces targets while the task is learned. With optim.sample_block the
    # cycle's batches come in one draw and the loss prefetches their neighbours and values
    cfg = _cfg(hcg={"eps2": 1.0})
    cfg["optim"]["sample_block"] = sample_block
    trainer = build_trainer(cfg)
    history = trainer.train()
    last = history[-1]
    assert history[0]["eval/success_rate"] < 0.5
    assert last["eval/success_rate"] >= 0.9
    hook = trainer.hooks[0]
    assert isinstance(hook, HCGHook) and hook.index.num_points > 0
    assert hook.sampler.curriculum.is_fitted
    for key in ("hcg/entropy_p_he", "hcg/entropy_p_skewed", "hcg/gmm_spread", "hcg/valid_fraction",
                "train/hcg/replaced_fraction", "train/hcg/mean_F", "train/hcg/unfamiliar_bound_gap",
                "train/relabel_fraction"):
        assert key in last, key
    assert last["train/hcg/neighbour_fraction"] > 0.5  # most next states have indexed neighbours
    # HCG's own parts acted (plain HER also learns this task): the curriculum was refitted every
    # curriculum_every = 5 cycles of the 50, and the bound replaced some targets on the way
    assert hook.sampler.curriculum.num_updates == 50 // 5
    assert max(h["train/hcg/replaced_fraction"] for h in history) > 0.0
    assert last["hcg/entropy_p_skewed"] != last["hcg/entropy_p_ve"]  # the skew moved the weights


def test_ablation_switches():
    t = build_trainer(_cfg(hcg={"curriculum": False}, epochs=1, cycles_per_epoch=1))
    assert type(t.replay_buffer.sampler) is HERSampler and t.hooks[0].sampler is None
    t = build_trainer(_cfg(hcg={"lower_bound": False}, epochs=1, cycles_per_epoch=1))
    assert isinstance(t.loss, HCGDDPGLoss) and not t.loss.use_bound
    assert isinstance(t.replay_buffer.sampler, HCGSampler)
    t = build_trainer(_cfg(hcg={"relative_goals": False}, epochs=1, cycles_per_epoch=1))
    assert t.hooks[0].index.goal_space == "absolute"


def test_hook_rebuilds_lazily_and_resume_restores_curriculum(tmp_path):
    cfg = _cfg(epochs=1, cycles_per_epoch=10, updates_per_cycle=5, test_episodes=2)
    trainer = build_trainer(cfg, run_dir=tmp_path)
    hook = trainer.hooks[0]
    versions = []
    for _ in range(7):  # 2 episodes a cycle, rebuild every 10 episodes
        trainer.collect()
        versions.append(hook.index.version)
    assert versions == [1, 1, 1, 1, 1, 2, 2]
    trainer.train()
    probe = torch.randn(8, 2)
    lp = trainer.replay_buffer.sampler.curriculum.log_prob(probe)
    resumed = build_trainer(_cfg(epochs=2, cycles_per_epoch=10, updates_per_cycle=5, test_episodes=2), run_dir=tmp_path)
    resumed.load_checkpoint(tmp_path)
    assert torch.equal(resumed.replay_buffer.sampler.curriculum.log_prob(probe), lp)
    resumed.train()
    assert resumed.hooks[0].index.num_points > 0 and resumed.counters.epoch == 2


def test_p_ve_from_hindsight_points_only():
    import pytest

    trainer = build_trainer(_cfg(hcg={"p_ve_points": "hindsight"}, epochs=1, cycles_per_epoch=2, updates_per_cycle=2))
    hook = trainer.hooks[0]
    for _ in range(3):
        trainer.collect()
    trainer.replay_buffer.sample()
    index = hook.index
    assert index.is_hindsight.any() and (~index.is_hindsight).any()
    # mark the original-goal points: none of them may reach p_ve
    index.index.payload["goal_feature"][~index.is_hindsight] = 1e6
    seen = []
    original_update = hook.sampler.update_curriculum

    def spy(feats, clusters):
        seen.append(feats.clone())
        return original_update(feats, clusters)

    hook.sampler.update_curriculum = spy
    hook.min_valid = 10**9  # the fallback (too few valid points) must keep to hindsight points as well
    hook.update_curriculum()
    assert len(seen) == 1 and len(seen[0]) > 0
    assert bool((seen[0] < 1e6).all())
    with pytest.raises(ValueError, match="p_ve_points"):
        build_trainer(_cfg(hcg={"p_ve_points": "both"}, epochs=1))
    with pytest.raises(ValueError, match="hindsight_fraction is 0"):
        build_trainer(_cfg(hcg={"p_ve_points": "hindsight", "hindsight_fraction": 0.0}, epochs=1))


def test_neighbour_values_follow_every_target_update():
    """optim.target_update_every=k moves the targets inside a cycle: every loss call must then
    see neighbour values of the current targets, not values cached before the move."""
    cfg = _cfg(epochs=1, cycles_per_epoch=3, updates_per_cycle=5, batch_size=64, test_episodes=1)
    cfg["optim"]["target_update_every"] = 2
    cfg["hcg"]["eps2"] = 1.0
    trainer = build_trainer(cfg)
    est = trainer.loss.value_estimator
    checked, stale = [], []
    forward = trainer.loss.forward

    def checked_forward(td):
        ok, ok_a = est.cached, est.cached_action
        if ok is not None and est._values_version == est.index.version and ok.any():
            ids = ok.nonzero().squeeze(-1)
            q_pi, q_a = est.target_values(est.index.index.payload[ids])
            checked.append(trainer.counters.grad_steps)
            # a value cached in a call of another row count may differ by the matmul's rounding (1e-8);
            # one cached before a target update differs by far more (the test fails with invalidate_cache a no-op)
            fresh_a = torch.allclose(q_a[ok_a[ids]], est._values_a[ids][ok_a[ids]], rtol=0, atol=1e-6)
            if not (torch.allclose(q_pi, est._values_pi[ids], rtol=0, atol=1e-6) and fresh_a):
                stale.append(trainer.counters.grad_steps)
        return forward(td)

    trainer.loss.forward = checked_forward
    try:
        for _ in range(3):
            trainer.collect()
            trainer.update()
            for hook in trainer.hooks:
                hook.after_cycle(trainer)
    finally:
        trainer.collector.shutdown()
    assert checked, "no loss call found cached neighbour values: the check never ran"
    assert not stale, f"neighbour values cached before a target update were used at gradient steps {stale}"


def test_ivf_recall_target_reaches_the_index_and_the_metrics():
    # 1,000 transitions of 20-step episodes over an IVF index (flat only up to 200 points)
    cfg = _cfg(hcg={"ivf_recall_target": 0.9, "flat_max_size": 200, "rebuild_every": 1}, epochs=1,
               cycles_per_epoch=5, updates_per_cycle=2, batch_size=64, test_episodes=1, episodes_per_cycle=10)
    trainer = build_trainer(cfg)
    index = trainer.hooks[0].index.index
    assert index.recall_target == 0.9
    trainer.train()
    assert index.index_type == "ivf" and index.measured_recall is not None
    assert index.measured_recall >= 0.9 or index.nprobe == index._search_index.nlist
    metrics = trainer.hooks[0].metrics()
    assert metrics["hcg/ivf_nprobe"] == index.nprobe and metrics["hcg/ivf_recall"] == index.measured_recall
    # without the target the keys are absent (the metrics of every earlier run stay as they were)
    plain = build_trainer(_cfg(hcg={"flat_max_size": 200, "rebuild_every": 1}, epochs=1, cycles_per_epoch=5,
                               updates_per_cycle=2, batch_size=64, test_episodes=1, episodes_per_cycle=10))
    plain.train()
    assert plain.hooks[0].index.index.index_type == "ivf"
    assert "hcg/ivf_nprobe" not in plain.hooks[0].metrics()
