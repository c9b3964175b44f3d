"""resolve_run: fresh runs, resume=PATH with command-line overrides, resume=auto."""
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_hcg.trainers.run import resolve_run

CONFIG = str(Path(__file__).resolve().parents[1] / "recipes" / "config")


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONFIG, version_base=None):
        return compose("ddpg_hcg", overrides=list(overrides))


def test_fresh_run_saves_resolved_config(tmp_path):
    cfg, run_dir = resolve_run(_cfg(f"logger.run_dir={tmp_path}/a", "seed=4"))
    assert run_dir == tmp_path / "a" and cfg.resume is None
    assert OmegaConf.load(run_dir / "config.yaml").seed == 4


def test_resume_auto_starts_then_continues(tmp_path):
    cfg, run_dir = resolve_run(_cfg(f"logger.run_dir={tmp_path}/a", "resume=auto", "trainer.epochs=3"))
    assert cfg.resume is None  # nothing to continue: a fresh run
    (run_dir / "checkpoint").mkdir()
    (run_dir / "checkpoint" / "trainer.pt").write_bytes(b"")
    # the saved config wins, except what this command line sets (trainer.epochs)
    overrides = [f"logger.run_dir={tmp_path}/a", "resume=auto", "trainer.epochs=5"]
    cfg, again = resolve_run(_cfg(*overrides, "seed=9"), cli_overrides=overrides)
    assert again == run_dir and cfg.resume == str(run_dir)
    assert cfg.trainer.epochs == 5 and cfg.seed == 0


def test_resume_of_a_folder_that_is_not_a_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        resolve_run(_cfg(f"resume={tmp_path}"))
