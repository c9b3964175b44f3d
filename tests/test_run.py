"""resolve_run: fresh runs, resume=PATH with command-line overrides, resume=auto."""

import pytest
from helpers import recipe_config as _cfg
from omegaconf import OmegaConf

from torchrl_hcg.trainers.run import resolve_run


def _fake_run(run_dir, cfg):
    """A run folder with its config and an (empty) committed checkpoint generation."""
    from torchrl_hcg.trainers.checkpoint import CheckpointDir

    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    CheckpointDir(run_dir).save(lambda gen: (gen / "x").write_text("x"), {"epoch": 1})


def test_fresh_run_resolves_without_writing(tmp_path):
    cfg, run_dir = resolve_run(_cfg(f"logger.run_dir={tmp_path}/a", "seed=4"))
    assert run_dir == tmp_path / "a" and cfg.resume is None and cfg.seed == 4
    assert not run_dir.exists()  # config.yaml is written by train_from_config, after the lock


def test_resume_auto_starts_then_continues(tmp_path):
    cfg, run_dir = resolve_run(_cfg(f"logger.run_dir={tmp_path}/a", "resume=auto", "trainer.epochs=3"))
    assert cfg.resume is None  # nothing to continue: a fresh run
    _fake_run(run_dir, cfg)
    # the saved config wins, except what this command line sets (trainer.epochs)
    overrides = [f"logger.run_dir={tmp_path}/a", "resume=auto", "trainer.epochs=5"]
    cfg, again = resolve_run(_cfg(*overrides, "seed=9"), cli_overrides=overrides)
    assert again == run_dir and cfg.resume == str(run_dir)
    assert cfg.trainer.epochs == 5 and cfg.seed == 0


def test_resume_of_a_folder_that_is_not_a_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        resolve_run(_cfg(f"resume={tmp_path}"))


def test_load_run_restores_an_hcg_run_with_its_index(tmp_path):
    import torch

    from torchrl_hcg.trainers import build_trainer
    from torchrl_hcg.trainers.run import load_run

    cfg = OmegaConf.create({
        "seed": 3, "env": {"name": "PointMassGoal-v0"}, "replay": {"size": 2000, "kind": "hcg"},
        "model": {"hidden": [16]}, "hcg": {"num_clusters": 4},
        "trainer": {"epochs": 2, "cycles_per_epoch": 2, "updates_per_cycle": 3, "batch_size": 16, "test_episodes": 1},
    })
    OmegaConf.save(cfg, tmp_path / "config.yaml")
    trained = build_trainer(cfg, run_dir=tmp_path)
    trained.train()
    trained.collector.shutdown()
    saved = torch.load(tmp_path / "checkpoint" / "trainer.pt", weights_only=True)  # plain data

    trainer = load_run(tmp_path / "checkpoint")  # the run folder or its checkpoint/
    try:
        # epochs × cycles × episodes × T
        assert trainer.counters.env_steps == trained.counters.env_steps == 2 * 2 * 2 * 25
        assert len(trainer.replay_buffer) == len(trained.replay_buffer)
        for (name, p), q in zip(trainer.policy.state_dict().items(), trained.policy.state_dict().values()):
            assert torch.equal(p, q), name
        assert saved["counters"]["env_steps"] == trainer.counters.env_steps
        hook = next(h for h in trainer.hooks if hasattr(h, "rebuild"))
        assert not hook.index.is_empty  # rebuilt from the restored buffer: the bound can be evaluated now
        # the same index the trained run held: its points and their payload
        old = next(h for h in trained.hooks if hasattr(h, "rebuild")).index.index
        assert torch.equal(hook.index.index.states, old.states)
        assert all(torch.equal(hook.index.index.payload[k], old.payload[k]) for k in old.payload.keys())  # noqa: SIM118 (iterating a TensorDict walks its batch)
        # and so the same Eq. 6 next-state values of one batch, bit for bit
        batch = trainer.replay_buffer.sample()
        value, info = trainer.loss.next_state_value(batch.clone())
        trained.loss.invalidate_cache()
        value_then, _ = trained.loss.next_state_value(batch.clone())
        assert value.shape == (16,) and torch.equal(value, value_then)
    finally:
        trainer.collector.shutdown()


def test_load_run_errors(tmp_path):
    from torchrl_hcg.trainers.run import load_run

    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        load_run(tmp_path)
    OmegaConf.save(OmegaConf.create({"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "her", "size": 100},
                                      "trainer": {"batch_size": 16}}),
                   tmp_path / "config.yaml")
    with pytest.raises(FileNotFoundError, match="No checkpoint"):
        load_run(tmp_path)
