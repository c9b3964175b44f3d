"""tests for torchrl_hcg.trainers.ddpg (the loop) and its checkpoints"""
import pytest
import torch
from helpers import coded_episodes, same_history

from torchrl_hcg.trainers import build_trainer, split_episodes

# an easy point-mass variant: goal radius 0.1, steps of up to 0.2, 20 steps an episode
EASY = {"tolerance": 0.1, "action_scale": 0.2, "max_episode_steps": 20}


def _cfg(**trainer):
    return {
        "seed": 0,
        "env": {"name": "PointMassGoal-v0", "kwargs": EASY},
        "replay": {"kind": "her", "size": 20_000},
        "model": {"hidden": [64, 64]},
        # the point mass pays one reward unit per step; the baselines action penalty
        # (1.0 · mean a²) costs as much as a step and makes slow, failing policies optimal
        "optim": {"action_l2": 0.0},
        "trainer": {"epochs": 8, "cycles_per_epoch": 10, "updates_per_cycle": 40, "batch_size": 256,
                    "test_episodes": 20, **trainer},
    }


@pytest.mark.slow
def test_ddpg_her_learns_point_mass():
    trainer = build_trainer(_cfg())
    history = trainer.train()
    c = trainer.counters
    assert (c.epoch, c.env_steps, c.episodes, c.grad_steps) == (8, 8 * 10 * 2 * 20, 160, 8 * 10 * 40)
    assert history[0]["eval/success_rate"] < 0.5  # it did not start solved
    assert history[-1]["eval/success_rate"] >= 0.9
    assert history[-1]["train/relabel_fraction"] == pytest.approx(0.8, abs=0.05)


def test_split_episodes_checks_alignment():
    eps = coded_episodes(range(3), 5)
    eps["step_count"] = torch.arange(5).expand(3, 5).unsqueeze(-1)
    assert split_episodes(eps.reshape(-1), 5).shape == torch.Size([3, 5])
    with pytest.raises(RuntimeError, match="not a whole number of episodes"):
        split_episodes(eps.reshape(-1)[:12], 5)
    shifted = eps.reshape(-1)[2:12]
    with pytest.raises(RuntimeError, match="not aligned"):
        split_episodes(shifted, 5)


def test_checkpoint_round_trip(tmp_path):
    trainer = build_trainer(_cfg(epochs=1, cycles_per_epoch=3, updates_per_cycle=5, test_episodes=2), run_dir=tmp_path)
    trainer.train()
    assert (tmp_path / "checkpoint" / "trainer.pt").exists()
    assert (tmp_path / "success_rate.png").exists()
    resumed = build_trainer(_cfg(epochs=2, cycles_per_epoch=3, updates_per_cycle=5, test_episodes=2), run_dir=tmp_path)
    resumed.load_checkpoint(tmp_path)
    assert resumed.counters.env_steps == trainer.counters.env_steps == 3 * 2 * 20
    assert resumed.counters.grad_steps == trainer.counters.grad_steps
    rb0, rb1 = trainer.replay_buffer, resumed.replay_buffer
    assert len(rb0) == len(rb1)
    rows = rb0.storage.shape[0]  # filled rows (the storage is preallocated to capacity)
    assert rows == 6
    assert (rb0.storage._storage[:rows] == rb1.storage._storage[:rows]).all()
    assert torch.equal(trainer.normalizer.obs.mean, resumed.normalizer.obs.mean)
    for k, v in trainer.loss.state_dict().items():
        assert torch.equal(v, resumed.loss.state_dict()[k]), k
    # the buffers' generators continue from the same state: identical next batches
    assert torch.equal(rb0.sample(32)["index"], rb1.sample(32)["index"])
    resumed.train()
    assert resumed.counters.epoch == 2 and resumed.counters.env_steps == 2 * trainer.counters.env_steps


@pytest.mark.parametrize("kind", ["her", "hcg", "cher"])
def test_same_seed_same_run(kind):
    small = {"epochs": 2, "cycles_per_epoch": 3, "updates_per_cycle": 4, "batch_size": 32, "test_episodes": 2}

    def run(seed):
        cfg = {**_cfg(**small), "seed": seed, "model": {"hidden": [16, 16]},
               "replay": {"size": 5000, "kind": kind},
               "hcg": {"rebuild_every": 2, "curriculum_every": 1, "num_clusters": 4}}
        trainer = build_trainer(cfg)
        history = trainer.train()
        params = torch.cat([p.detach().flatten() for p in trainer.loss.parameters()])
        return params, [r["eval/return"] for r in history]

    (p0, h0), (p1, h1), (p2, _) = run(0), run(0), run(1)
    assert torch.equal(p0, p1) and h0 == h1
    assert not torch.equal(p0, p2)


def _first_goals(trainer, rows):
    return trainer.replay_buffer.storage._storage["desired_goal"][rows, 0]


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])  # 2: env worker processes
def test_resume_evaluates_the_same_episodes_and_does_not_replay_training_goals(tmp_path, workers):
    from torchrl_hcg.envs import env_rng_state

    small = {"epochs": 1, "cycles_per_epoch": 2, "updates_per_cycle": 2, "test_episodes": 3}
    def cfg(**t):
        return {**_cfg(**{**small, **t}), "env": {"name": "PointMassGoal-v0", "kwargs": EASY, "num_workers": workers}}

    straight = build_trainer(cfg(epochs=2))
    straight.train()
    first = build_trainer(cfg(), run_dir=tmp_path)
    first.train()
    resumed = build_trainer(cfg(epochs=2), run_dir=tmp_path)
    resumed.load_checkpoint(tmp_path)
    resumed.train()
    # the evaluation env continues its stream: the same eval episodes as the uninterrupted run
    assert torch.equal(env_rng_state(resumed.eval_env)["torch"], env_rng_state(straight.eval_env)["torch"])
    # the training envs continue their streams (put back to their state at the checkpoint):
    # the episodes after the resume are not a replay of the run's first episodes (which is
    # what reseeding with `seed` gave)
    n = first.counters.episodes
    assert torch.equal(_first_goals(resumed, slice(0, n)), _first_goals(straight, slice(0, n)))
    assert not torch.isclose(_first_goals(resumed, slice(n, 2 * n)), _first_goals(resumed, slice(0, n))).all(-1).any()
    for t in (straight, first, resumed):
        t.collector.shutdown()


@pytest.mark.parametrize("kind, workers", [("her", 1), ("cher", 1), ("ebp", 1), ("hcg", 1),
                                           pytest.param("her", 2, marks=pytest.mark.slow),
                                           pytest.param("hcg", 2, marks=pytest.mark.slow)])
def test_a_resumed_run_equals_the_uninterrupted_run(tmp_path, kind, workers):
    """A run stopped after epoch 1 and resumed from its checkpoint gives the uninterrupted
    run's epoch 2 exactly: the training envs are put back to the state their last reset
    started from (and, in worker processes, the exploration noise's generator), so the
    same episodes are collected with the same noise, stored and trained on; HCG's index is
    rebuilt from the rows its last build read, with the normaliser of then."""
    small = {"epochs": 1, "cycles_per_epoch": 3, "updates_per_cycle": 3, "test_episodes": 2, "batch_size": 32}

    def cfg(**t):
        c = _cfg(**{**small, **t})
        c["replay"]["kind"] = kind
        c["env"]["num_workers"] = workers
        c["trainer"]["episodes_per_cycle"] = 2
        c["ebp"] = {"energy": "constant"}  # the point mass has no object energy
        c["cher"] = {"num_candidates": 32, "num_selected": 16}
        c["hcg"] = {"num_clusters": 4, "rebuild_every": 4, "curriculum_every": 2}  # a rebuild between checkpoints
        return c

    # each trainer is built right before it trains: building seeds the process's generators
    trainers = [build_trainer(cfg(epochs=2))]
    try:
        straight = trainers[0]
        straight.train()
        trainers.append(build_trainer(cfg(), run_dir=tmp_path))
        trainers[1].train()
        trainers[1].collector.shutdown()
        trainers.append(build_trainer(cfg(epochs=2), run_dir=tmp_path))
        resumed = trainers[2]
        resumed.load_checkpoint(tmp_path)
        resumed.train()

        def logged(t):
            return {k: v for k, v in t.counters.history[-1].items() if not k.startswith("time/") and k != "wall_time"
                    and k != "hcg/index_build_s"}

        assert same_history([logged(resumed)], [logged(straight)])  # NaN equal to NaN
        a, b = straight.replay_buffer.storage, resumed.replay_buffer.storage
        n = len(straight.replay_buffer)
        assert n == len(resumed.replay_buffer) == 2 * 3 * 2 * EASY["max_episode_steps"]  # 2 epochs x 3 cycles x 2 eps
        for key in ("observation", "desired_goal", "action"):
            assert torch.equal(a[:n][key], b[:n][key]), key
        for p, q in zip(straight.loss.actor_network_params.values(True, True),
                        resumed.loss.actor_network_params.values(True, True)):
            assert torch.equal(p, q)
    finally:
        for t in trainers:
            t.collector.shutdown()


def test_worker_policies_receive_new_weights_every_cycle():
    trainer = build_trainer(_cfg(epochs=1, cycles_per_epoch=3, updates_per_cycle=1, test_episodes=1))
    calls = []
    original = trainer.collector.update_policy_weights_
    trainer.collector.update_policy_weights_ = lambda *a, **k: (calls.append(1), original(*a, **k))
    trainer.train()
    assert len(calls) == 3


@pytest.mark.slow
def test_two_env_worker_processes():
    cfg = _cfg(epochs=1, cycles_per_epoch=2, updates_per_cycle=2, test_episodes=1)
    cfg["env"]["num_workers"] = 2
    trainer = build_trainer(cfg)
    try:
        trainer.train()
        st = trainer.replay_buffer.storage
        assert st.shape[0] == 4  # 2 cycles × 2 episodes, one per worker
        assert bool((st._storage["step_count"][:4, 0] == 0).all())  # every row starts an episode
        assert bool(st._storage["next", "done"][:4, -1].all())
    finally:
        trainer.collector.shutdown()


def _acts_like(policy, episodes):
    """Whether ``episodes``' actions are what the deterministic ``policy`` gives on their observations."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = episodes.exclude("action", "next").clone()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return torch.allclose(policy(td)["action"], episodes["action"], atol=1e-5)


@pytest.mark.parametrize("workers, collection", [(1, "sync"), pytest.param(2, "sync", marks=pytest.mark.slow),
                                                 pytest.param(2, "overlap", marks=pytest.mark.slow)])
def test_initial_random_steps_act_at_random_for_whole_cycles_then_the_actor(workers, collection):
    """explore.initial_random_steps (mrl's initial_explore): with noise and random actions off,
    a cycle collected while fewer steps were stored acts uniformly at random, the next ones are
    the actor's actions exactly; a trainer resumed past the phase (its counters) acts with the
    actor from its first cycle, also in worker processes (shared with the learner's module, or
    their own copy under ``overlap``: the flag is sent with the weights)."""
    import copy

    steps = 2 * EASY["max_episode_steps"]  # one cycle of 2 episodes

    def make():
        cfg = _cfg(epochs=1, cycles_per_epoch=3, updates_per_cycle=0, test_episodes=1)
        cfg["env"].update(num_workers=workers, collection=collection)
        cfg["explore"] = {"noise_eps": 0.0, "random_eps": 0.0, "initial_random_steps": steps}
        return build_trainer(cfg)

    trainer = make()
    try:
        before = copy.deepcopy(trainer.policy)
        first = trainer.collect()
        assert trainer.counters.env_steps == steps and trainer.exploration.random_only
        assert not _acts_like(before, first)
        a = first["action"]
        assert abs(a.mean().item()) < 0.1 and abs(a.std().item() - 3**-0.5) < 0.06  # U(-1, 1)
        before = copy.deepcopy(trainer.policy)
        second = trainer.collect()
        assert not trainer.exploration.random_only and _acts_like(before, second)
    finally:
        trainer.collector.shutdown()
    resumed = make()
    try:
        assert resumed.exploration.random_only  # built for a fresh run
        resumed.counters.env_steps = steps  # as load_state_dict restores them
        before = copy.deepcopy(resumed.policy)
        assert _acts_like(before, resumed.collect())
    finally:
        resumed.collector.shutdown()


def test_target_update_every_steps_the_targets_every_k_gradient_steps():
    """optim.target_update_every=k: one polyak step after every k-th gradient step of the run
    (2 and 4 of the first 5, then 6, 8, 10); default: one after each cycle's updates."""
    for every, expected in ((2, [2, 3]), (None, [1, 1])):
        cfg = _cfg(epochs=1, cycles_per_epoch=2, updates_per_cycle=5, batch_size=16, test_episodes=1)
        cfg["optim"]["target_update_every"] = every
        trainer = build_trainer(cfg)
        try:
            calls = []

            def counted(step=trainer.target_updater.step, trainer=trainer, calls=calls):
                calls.append(trainer.counters.grad_steps)
                step()

            trainer.target_updater.step = counted
            counts = []
            for _ in range(2):
                trainer.collect()
                n = len(calls)
                trainer.update()
                counts.append(len(calls) - n)
            assert counts == expected, (every, calls)
            if every:
                assert calls == [2, 4, 6, 8, 10]
        finally:
            trainer.collector.shutdown()
