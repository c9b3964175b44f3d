"""tests for torchrl_hcg.trainers.config: the structured schema is the single source of defaults"""
import dataclasses
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from torchrl_hcg.data.hcg_sampler import CANDIDATE_POOLS
from torchrl_hcg.objectives.bounds import BOUND_MODES, FAMILIARITY_RULES
from torchrl_hcg.objectives.value import BOUND_VALUES
from torchrl_hcg.trainers import validate_config
from torchrl_hcg.trainers.config import HCGConfig, RecipeConfig, check_fields, merge_config, register_configs

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = str(ROOT / "recipes" / "config")


def _compose(overrides=()):
    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose(config_name="ddpg_hcg", overrides=list(overrides))


def _plain(cfg):
    out = OmegaConf.to_container(cfg, resolve=False)
    out.get("logger", {}).pop("run_dir", None)  # ${now:...} differs by the second
    return out


def test_recipe_yaml_adds_nothing_to_the_schema():
    """The yaml keeps presets only: the recipe's default config is the schema's defaults."""
    assert _plain(_compose()) == _plain(OmegaConf.structured(RecipeConfig))


@pytest.mark.parametrize("scale, changed", [
    ("w2", {"env.num_workers": 2, "trainer.episodes_per_cycle": 4, "trainer.batch_size": 512}),
    ("paper", {"env.num_workers": 2, "threads": 2, "replay.size": 2_000_000, "trainer.epochs": 10,
               "trainer.episodes_per_cycle": 40, "trainer.batch_size": 5120, "trainer.test_episodes": 200,
               "trainer.eval_envs": 20, "trainer.eval_seed": 1_000_000}),
    ("preset=fast", {"model.layer_norm": True, "replay.kind": "her", "replay.actual_fraction": 0.5,
                     "replay.actual_warm_up": 25_000, "trainer.epochs": 60, "trainer.updates_per_cycle": 50,
                     "trainer.batch_size": 2000, "trainer.test_episodes": 100, "trainer.eval_envs": 10,
                     "trainer.eval_seed": 1_000_000, "explore.noise_eps": 0.1, "explore.random_eps": 0.2,
                     "explore.initial_random_steps": 10_000, "optim.action_l2": 0.01,
                     "optim.target_update_every": 10, "optim.precision": "auto"}),
    ("preset=mrl", {"model.layer_norm": True, "replay.kind": "her", "replay.actual_fraction": 0.5,
                    "replay.actual_warm_up": 25_000, "trainer.epochs": 60, "trainer.updates_per_cycle": 50,
                    "trainer.batch_size": 1024, "trainer.test_episodes": 100, "trainer.eval_envs": 10,
                    "trainer.eval_seed": 1_000_000, "explore.noise_eps": 0.1, "explore.random_eps": 0.2,
                    "explore.initial_random_steps": 10_000, "optim.action_l2": 0.01,
                    "optim.target_update_every": 10}),
])
def test_scale_presets_change_only_their_fields(scale, changed):
    cfg = _compose([scale if "=" in scale else f"scale={scale}"])  # a scale, or another group's option
    base = OmegaConf.structured(RecipeConfig)
    for key, value in changed.items():
        assert OmegaConf.select(cfg, key) == value, key
        OmegaConf.update(base, key, value)
    assert _plain(cfg) == _plain(base)
    validate_config(cfg)  # a preset passes the schema's checks


@pytest.mark.parametrize("override, pattern", [
    ("hcg.eps_2=0.5", r"hcg\.eps_2"),  # misspelt key
    ("trainer.batch_size=abc", r"trainer\.batch_size"),  # wrong type
])
def test_hydra_refuses_unknown_keys_and_wrong_types(override, pattern):
    with pytest.raises(ConfigCompositionException) as info:
        _compose([override])
    assert pattern.replace("\\", "") in str(info.value.__cause__ or info.value)


def test_hydra_converts_types_from_the_schema():
    cfg = _compose(["trainer.batch_size=512", "hcg.lipschitz=2", "hcg.state_weight=balanced",
                    "hcg.max_index_points=null", "optim.fused=true"])
    assert cfg.trainer.batch_size == 512 and isinstance(cfg.trainer.batch_size, int)
    assert cfg.hcg.lipschitz == 2.0 and isinstance(cfg.hcg.lipschitz, float)
    assert cfg.hcg.state_weight == "balanced" and cfg.hcg.max_index_points is None and cfg.optim.fused is True


def test_defaults_pass_their_own_checks_and_choices_are_the_modules():
    check_fields(OmegaConf.structured(RecipeConfig))
    meta = {f.name: f.metadata for f in dataclasses.fields(HCGConfig)}
    assert meta["bound_mode"]["choices"] == BOUND_MODES
    assert meta["familiarity"]["choices"] == FAMILIARITY_RULES
    assert meta["candidate_pool"]["choices"] == CANDIDATE_POOLS
    assert meta["bound_values"]["choices"] == BOUND_VALUES


def test_merge_fills_defaults_under_a_partial_config():
    cfg = merge_config({"env": {"name": "PointMassGoal-v0"}, "hcg": {"eps2": "0.2"}})
    assert cfg.env.num_workers == 1 and cfg.hcg.eps2 == 0.2 and cfg.hcg.lipschitz == 5.0
    assert cfg.replay.kind == "hcg" and list(cfg.model.hidden) == [256, 256, 256]


@pytest.mark.parametrize("over, pattern", [
    ({"hcg": {"alpha": 0.5}}, r"hcg\.alpha=0\.5 is not allowed; expected a number >= -1 and <= 0\."),
    ({"explore": {"random_eps": 1.5}}, r"explore\.random_eps=1\.5 is not allowed; expected a number >= 0 and <= 1\."),
    ({"optim": {"polyak": 1.0}}, r"optim\.polyak=1\.0 is not allowed; expected a number >= 0 and < 1\."),
    ({"hcg": {"min_neighbours": True}}, r"Config field hcg\.min_neighbours: Value 'True' of type 'bool'"),
    ({"cher": {"lambda_reset": "cycle"}},
     r"cher\.lambda_reset='cycle' is unknown; expected one of \['never', 'epoch'\]"),
    ({"ebp": {"energy": "kinetic"}}, r"ebp\.energy='kinetic' is unknown"),
    ({"trainer": {"eval_seed": -1}}, r"trainer\.eval_seed=-1 is not allowed; expected a number >= 0\."),
    ({"optim": {"target_update_every": 0}}, r"optim\.target_update_every=0 is not allowed; expected a number >= 1\."),
    ({"explore": {"initial_random_steps": -1}}, r"explore\.initial_random_steps=-1 is not allowed"),
    ({"replay": {"actual_warm_up": 2.5}}, r"Config field replay\.actual_warm_up: Value '2\.5' of type 'float'"),
    ({"envs": {"name": "FetchPush-v4"}}, r"Config field envs is unknown"),
    ({"hcg": {"ivf_recall_target": 1.5}},
     r"hcg\.ivf_recall_target=1\.5 is not allowed; expected a number > 0 and <= 1\."),
])
def test_bad_values_name_the_dotted_field_and_what_is_allowed(over, pattern):
    with pytest.raises(ValueError, match=pattern):
        merge_config(over)


def test_none_passes_where_the_field_is_optional():
    cfg = merge_config({"optim": {"gamma": None}, "trainer": {"eval_seed": None}, "ebp": {"clip_energy": None}})
    assert cfg.optim.gamma is None and cfg.trainer.eval_seed is None and cfg.ebp.clip_energy is None
    assert merge_config({}).hcg.ivf_recall_target is None
    assert merge_config({"hcg": {"ivf_recall_target": 0.9}}).hcg.ivf_recall_target == 0.9


def test_committed_runs_configs_merge_into_the_schema():
    """load_run and resume read a run's saved config.yaml through the schema: every committed
    run folder's config must still be accepted."""
    paths = sorted((ROOT / "docs" / "runs").glob("**/config.yaml"))
    assert paths, "no committed run configs found"
    for path in paths:
        merge_config(OmegaConf.load(path))


def test_fast_preset_builds_her_with_actual_goals_and_layer_norm():
    """preset=fast reaches the parts: the sampler draws actual goals, both networks carry
    LayerNorm, and a cycle of its update schedule runs (sizes shrunk for the test)."""
    import torch

    from torchrl_hcg.trainers import build_trainer

    cfg = _compose(["preset=fast", "env.name=FetchPush-v4", "trainer.batch_size=64", "trainer.updates_per_cycle=2",
                    "model.hidden=[32]", "replay.size=5000", "trainer.test_episodes=10", "trainer.checkpoint_every=0"])
    trainer = build_trainer(cfg)
    try:
        assert trainer.replay_buffer.sampler.actual_fraction == 0.5
        for net in (trainer.policy, trainer.loss.value_network):  # the actor and the critic
            assert any(isinstance(m, torch.nn.LayerNorm) for m in net.modules()), net
        trainer.collect()
        metrics = trainer.update()
        assert all(torch.isfinite(torch.as_tensor(v)) for v in metrics.values())
    finally:
        trainer.collector.shutdown()
