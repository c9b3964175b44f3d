"""tests for torchrl_hcg.trainers.overlap: collection overlapped with learning (env.collection=overlap)
and the Ray collectors (env.backend=ray)"""
import pytest
import torch
from helpers import poison_second_collect
from tensordict.nn import TensorDictModule

from torchrl_hcg.envs import make_goal_env
from torchrl_hcg.trainers import GoalDDPGTrainer, build_trainer, validate_config
from torchrl_hcg.trainers.builder import make_collector
from torchrl_hcg.trainers.finite import NonFiniteError
from torchrl_hcg.trainers.overlap import BackgroundCollection, has_ray, ray_init_config

T = 20
EASY = {"tolerance": 0.1, "action_scale": 0.2, "max_episode_steps": T}


def _cfg(collection="overlap", workers=1, **trainer):
    return {
        "seed": 0,
        "env": {"name": "PointMassGoal-v0", "kwargs": EASY, "num_workers": workers, "collection": collection},
        "replay": {"kind": "her", "size": 20_000},
        "model": {"hidden": [32, 32]},
        "optim": {"action_l2": 0.0},
        "trainer": {"epochs": 2, "cycles_per_epoch": 3, "updates_per_cycle": 3, "batch_size": 32,
                    "test_episodes": 2, "episodes_per_cycle": 2, **trainer},
    }


def _logged(trainer):
    return [{k: v for k, v in r.items() if not k.startswith(("time/", "hcg/index_build")) and k != "wall_time"}
            for r in trainer.counters.history]


def _rows(trainer):
    """The stored episodes [n, T] (the storage is preallocated to capacity)."""
    return trainer.replay_buffer.storage._storage[: len(trainer.replay_buffer) // T]


class _Seen:
    """Records every episode the hooks are shown (after_extend)."""

    def __init__(self):
        self.goals = []

    def after_extend(self, trainer, episodes):
        self.goals.append(episodes["desired_goal"][:, 0].clone())


def _check_whole_and_once(trainer, seen, episodes):
    rows = _rows(trainer)
    assert rows.shape == torch.Size([episodes, T])
    assert bool((rows["step_count"][:, 0] == 0).all()) and bool((rows["step_count"][:, -1] == T - 1).all())
    assert bool(rows["next", "truncated"][:, -1].all()) and not bool(rows["next", "truncated"][:, :-1].any())
    goals = rows["desired_goal"][:, 0]
    assert torch.unique(goals, dim=0).shape[0] == episodes  # no episode stored twice
    assert torch.equal(torch.cat(seen.goals), goals)  # the hooks saw each stored episode, once, in order
    c = trainer.counters
    assert (c.episodes, c.env_steps) == (episodes, episodes * T)
    assert int(trainer.normalizer.obs.count) == episodes * T  # T relabelled samples per episode, once each


# ---------------------------------------------------------------------- the background thread
def test_background_collection_raises_the_collectors_error_in_the_learner():
    def broken():
        raise RuntimeError("worker died")
        yield  # pragma: no cover

    bg = BackgroundCollection()
    bg.start(broken())
    with pytest.raises(RuntimeError, match="worker died"):
        bg.wait()
    assert not bg.in_flight
    with pytest.raises(RuntimeError, match="start"):
        bg.wait()
    bg.start(iter([1]))
    with pytest.raises(RuntimeError, match="already"):
        bg.start(iter([2]))
    assert bg.wait()[0] == 1


def test_ray_init_config_starts_a_local_instance_or_joins_the_address():
    assert ray_init_config(None, 3) == {"num_cpus": 3, "include_dashboard": False}
    assert ray_init_config("auto", 3) == {"address": "auto"}


# ---------------------------------------------------------------------- config
def test_sync_is_the_default_and_the_loop_without_the_field():
    without = _cfg(epochs=1, cycles_per_epoch=2, updates_per_cycle=2)
    del without["env"]["collection"]
    a = build_trainer(without)
    assert a.collection == "sync" and a.collector_policy is None  # the in-process collector shares the policy
    a.train()
    b = build_trainer(_cfg("sync", epochs=1, cycles_per_epoch=2, updates_per_cycle=2))
    b.train()
    assert _logged(a) == _logged(b)
    assert torch.equal(_rows(a)["action"], _rows(b)["action"])
    for p, q in zip(a.loss.parameters(), b.loss.parameters()):
        assert torch.equal(p, q)
    assert a.counters.history[-1]["time/collect_wait_s"] > 0


@pytest.mark.parametrize("env, pattern", [
    ({"collection": "async"}, r"env\.collection='async' is unknown; expected one of \['sync', 'overlap'\]"),
    ({"backend": "mpi"}, r"env\.backend='mpi' is unknown; expected one of \['local', 'ray'\]"),
    ({"ray_address": "auto"}, r"env\.ray_address='auto' is for env\.backend=ray \(got env\.backend='local'\)"),
])
def test_bad_collection_values_name_the_field(env, pattern):
    cfg = _cfg()
    cfg["env"].update(env)
    with pytest.raises(ValueError, match=pattern):
        validate_config(cfg)


def test_ray_backend_without_ray_names_the_extra(monkeypatch):
    monkeypatch.setattr("torchrl_hcg.trainers.builder.has_ray", lambda: False)
    cfg = _cfg()
    cfg["env"]["backend"] = "ray"
    with pytest.raises(ValueError, match=r"env\.backend='ray' needs the ray package: pip install 'torchrl-hcg\["):
        validate_config(cfg)


def test_ray_backend_refuses_a_gpu_learner(monkeypatch):
    monkeypatch.setattr("torchrl_hcg.trainers.builder.has_ray", lambda: True)
    monkeypatch.setattr("torchrl_hcg.trainers.builder.resolve_device", lambda d: torch.device("cuda"))
    cfg = _cfg()
    cfg["env"]["backend"] = "ray"
    with pytest.raises(ValueError, match=r"env\.backend='ray' with device='cpu'.*not supported yet"):
        validate_config(cfg)


def test_a_resume_may_change_the_collection_but_not_the_workers():
    from torchrl_hcg.trainers.run import check_resume_overrides

    saved = validate_config(_cfg("sync"))
    cli = check_resume_overrides(saved, ["env.collection=overlap", "env.backend=ray", "env.ray_address=auto"])
    assert (cli.env.collection, cli.env.backend, cli.env.ray_address) == ("overlap", "ray", "auto")
    with pytest.raises(ValueError, match=r"env\.num_workers: 2 \(the run has 1\)"):
        check_resume_overrides(saved, ["env.num_workers=2"])


def test_overlap_needs_a_collector_of_its_own():
    trainer = build_trainer(_cfg("sync", epochs=1, cycles_per_epoch=1, updates_per_cycle=1))
    with pytest.raises(ValueError, match="collection='overlap' needs a collector whose envs run in other processes"):
        GoalDDPGTrainer(collector=trainer.collector, replay_buffer=trainer.replay_buffer, loss=trainer.loss,
                        normalizer=trainer.normalizer, eval_env=trainer.eval_env, policy=trainer.policy, horizon=T,
                        collection="overlap")
    with pytest.raises(RuntimeError, match="collection='overlap'"):
        trainer.collect_ahead()


# ---------------------------------------------------------------------- overlap
@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_overlap_stores_whole_episodes_each_once_with_exact_counts(workers):
    trainer = build_trainer(_cfg(workers=workers))
    seen = _Seen()
    trainer.hooks.append(seen)
    try:
        assert trainer.collection == "overlap" and type(trainer.collector).__name__ == "MultiSyncCollector"
        history = trainer.train()
        _check_whole_and_once(trainer, seen, 2 * 3 * 2)
        assert trainer.counters.grad_steps == 2 * 3 * 3
        assert not trainer._background.in_flight  # nothing collected past the run's end
        assert all(r["time/collect_wait_s"] >= 0 and r["time/env_steps_per_s"] > 0 for r in history)
        # the worker envs differ (seeded apart), and so do their episodes
        assert torch.unique(_rows(trainer)["desired_goal"][:, 0], dim=0).shape[0] == 12
    finally:
        trainer.collector.shutdown()


class _Version(torch.nn.Module):
    """A policy whose action reveals its weights' version: every action is 0.01 * version."""

    def __init__(self):
        super().__init__()
        self.register_buffer("version", torch.zeros(()))

    def forward(self, goal):
        return torch.zeros_like(goal) + 0.01 * self.version


class _Bump:
    """After each cycle's updates the learner's weights are one version newer."""

    def __init__(self, module):
        self.module = module

    def after_cycle(self, trainer):
        self.module.version += 1


@pytest.mark.parametrize("collection", ["sync", "overlap"])
def test_overlap_collects_with_the_weights_one_cycle_behind(collection):
    cycles, epochs = 4, 2
    trainer = build_trainer(_cfg(collection, epochs=epochs, cycles_per_epoch=cycles, updates_per_cycle=1))
    trainer.collector.shutdown()
    learner = TensorDictModule(_Version(), ["desired_goal"], ["action"])
    env_fn = lambda: make_goal_env("PointMassGoal-v0", seed=0, **EASY)  # noqa: E731
    trainer.collector = make_collector(env_fn, learner, 2 * T, 1, 0, direct_policy=False, collection=collection)
    trainer.collector_policy = learner if collection == "overlap" else None
    trainer.hooks.append(_Bump(learner.module))
    try:
        trainer.train()
        # one version per cycle: the version each cycle's episodes were collected with
        used = (_rows(trainer)["action"][::2, :, 0] / 0.01).round()
        assert bool((used == used[:, :1]).all())  # one version for a whole episode
        used = used[:, 0].long().tolist()
        cycle = list(range(epochs * cycles))
        if collection == "sync":
            expected = cycle  # cycle g is collected after g updates
        else:  # after g - 1: one behind, except each epoch's first cycle (nothing collected across an evaluation)
            expected = [g if g % cycles == 0 else g - 1 for g in cycle]
        assert used == expected
    finally:
        trainer.collector.shutdown()


def test_overlap_checks_the_collected_episodes_for_nan(monkeypatch):
    trainer = build_trainer(_cfg(epochs=1, cycles_per_epoch=3, updates_per_cycle=1))
    poison_second_collect(monkeypatch)
    try:
        with pytest.raises(NonFiniteError, match=r"Non-finite collected observation"):
            trainer.train()
        assert len(trainer.replay_buffer) == 2 * T  # the NaN cycle was not stored
        assert not trainer._background.in_flight  # the batch collected ahead was waited for, then dropped
    finally:
        trainer.collector.shutdown()


def _resumable(workers, **trainer):
    return _cfg(workers=workers, **{"epochs": 1, "cycles_per_epoch": 3, **trainer})


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_overlap_resume_after_a_checkpoint_loses_and_duplicates_nothing(tmp_path, workers):
    """Resumed after epoch 1's checkpoint (nothing in flight), the run stores every episode
    once; on the local backend it even collects the uninterrupted run's episodes."""
    trainers = []
    try:
        trainers.append(build_trainer(_resumable(workers, epochs=2)))
        straight = trainers[-1]
        straight.train()
        trainers.append(build_trainer(_resumable(workers), run_dir=tmp_path))
        trainers[-1].train()
        trainers[-1].collector.shutdown()
        trainers.append(build_trainer(_resumable(workers, epochs=2), run_dir=tmp_path))
        resumed = trainers[-1]
        resumed.load_checkpoint(tmp_path)
        seen = _Seen()
        resumed.hooks.append(seen)  # after the load: the checkpoint holds no state for it
        resumed.train()
        c, s = resumed.counters, straight.counters
        assert (c.epoch, c.episodes, c.env_steps, c.grad_steps) == (s.epoch, s.episodes, s.env_steps, s.grad_steps)
        rows = _rows(resumed)
        assert rows.shape[0] == 2 * 3 * 2
        assert torch.unique(rows["desired_goal"][:, 0], dim=0).shape[0] == 12  # nothing stored twice
        assert torch.equal(torch.cat(seen.goals), rows["desired_goal"][6:, 0])  # the hooks saw epoch 2's, once
        for key in ("observation", "desired_goal", "action"):
            assert torch.equal(rows[key], _rows(straight)[key]), key
        assert _logged(resumed) == _logged(straight)
    finally:
        for t in trainers:
            t.collector.shutdown()


@pytest.mark.slow
def test_overlap_checkpoint_with_a_batch_in_flight_stores_it_once(tmp_path):
    """A checkpoint taken while the next cycle's episodes are being collected (from
    ``on_cycle``) waits for them and saves them unstored; the resumed run stores them as
    that cycle's: the same episodes, counters and metrics as the run that went on."""
    saved = {}

    def save_in_flight(trainer):
        if trainer.counters.epoch == 0 and trainer.counters.cycle == 1:
            assert trainer._background.in_flight  # cycle 1's episodes are being collected
            trainer.save_checkpoint(tmp_path / "in_flight")  # the run's own checkpoints go on in tmp_path
            saved["episodes"] = trainer.counters.episodes
            assert trainer._pending_batch is not None and not trainer._background.in_flight

    trainers = []
    try:
        trainers.append(build_trainer(_resumable(1, epochs=2)))
        straight = trainers[-1]
        straight.train()
        trainers.append(build_trainer(_resumable(1, epochs=2), run_dir=tmp_path, on_cycle=save_in_flight))
        went_on = trainers[-1]
        went_on.train()
        assert saved["episodes"] == 2  # the batch in flight was not stored by the save
        trainers.append(build_trainer(_resumable(1, epochs=2)))
        resumed = trainers[-1]
        resumed.load_checkpoint(tmp_path / "in_flight")
        assert resumed._pending_batch is not None and resumed.counters.episodes == 2
        resumed.train()
        for t in (went_on, resumed):
            assert t.counters.episodes == straight.counters.episodes == 12
            assert torch.equal(_rows(t)["desired_goal"], _rows(straight)["desired_goal"])
            assert torch.equal(_rows(t)["action"], _rows(straight)["action"])
            assert _logged(t) == _logged(straight)
    finally:
        for t in trainers:
            t.collector.shutdown()


# ---------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_cluster():
    """A local two-worker Ray cluster for the module's Ray tests."""
    if not has_ray():
        pytest.skip("ray is not installed (pip install 'torchrl-hcg[distributed]')")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("collection", ["sync", "overlap"])
def test_ray_collectors_train_on_whole_episodes_with_exact_counts(ray_cluster, tmp_path, collection):
    """Two Ray actors (TorchRL's RayCollector) collect for the trainer, in either collection:
    whole episodes, each stored once, exact counters, the learner's weights sent to both;
    a checkpoint resumes on new actors without losing or duplicating episodes (overlap)."""
    def cfg(**t):
        c = _cfg(collection, workers=2, **{"epochs": 1, "cycles_per_epoch": 2, "episodes_per_cycle": 4, **t})
        c["env"]["backend"] = "ray"
        return c

    trainers = []
    try:
        trainers.append(build_trainer(cfg(), run_dir=tmp_path))
        trainer = trainers[-1]
        assert type(trainer.collector).__name__ == "RayCollector" and trainer.collector_policy is not None
        seen = _Seen()
        trainer.hooks.append(seen)
        trainer.train()
        _check_whole_and_once(trainer, seen, 2 * 4)
        # the actors play the learner's current weights and normaliser once they are sent
        trainer.sync_policy()
        learner = trainer.collector_policy.state_dict()
        for remote in trainer.collector.map_fn("policy.state_dict"):
            for key, value in learner.items():
                assert torch.equal(remote[key], value), key
        trainer.collector.shutdown()
        if collection == "sync":
            return  # the resume below does not depend on the collection
        trainers.append(build_trainer(cfg(epochs=2), run_dir=tmp_path))
        resumed = trainers[-1]
        resumed.hooks.append(_Seen())  # as the saved trainer's hooks (no state)
        resumed.load_checkpoint(tmp_path)
        assert resumed._collector_rewound  # the actors' envs were put back to their state at the checkpoint
        resumed.train()
        rows = _rows(resumed)
        assert resumed.counters.episodes == rows.shape[0] == 2 * 2 * 4
        assert torch.unique(rows["desired_goal"][:, 0], dim=0).shape[0] == 16
        assert bool((rows["step_count"][:, 0] == 0).all())
    finally:
        for t in trainers:
            t.collector.shutdown()
