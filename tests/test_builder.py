"""tests for torchrl_hcg.trainers.builder: configuration errors name the field"""
import pytest

from torchrl_hcg.data import HCGSampler, HERSampler
from torchrl_hcg.trainers import build_trainer, validate_config


def _cfg(**over):
    cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "her", "size": 1000},
           "trainer": {"batch_size": 64, "epochs": 1}}
    for dotted, value in over.items():
        node = cfg
        *path, last = dotted.split("__")
        for p in path:
            node = node.setdefault(p, {})
        node[last] = value
    return cfg


@pytest.mark.parametrize(
    "over, pattern",
    [
        ({"replay__kind": "prioritised"}, r"replay\.kind='prioritised' is unknown; expected one of"),
        ({"replay__size": 0}, r"replay\.size=0 is not allowed; expected a number >= 1"),
        ({"replay__size": -5}, r"replay\.size=-5 is not allowed; expected a number >= 1"),
        ({"trainer__epochs": 0}, r"trainer\.epochs=0 is not allowed; expected a number >= 1"),
        ({"trainer__epochs": "ten"}, r"Config field trainer\.epochs: Value 'ten' of type 'str' could not be converted"),
        ({"trainer__epochs": 2.5}, r"Config field trainer\.epochs: Value '2\.5' of type 'float'"),
        ({"hcg__eps_2": 0.5}, r"Config field hcg\.eps_2 is unknown \(not in the schema"),
        ({"model__hidden": [64, 0]}, r"model\.hidden=\[64, 0\] is not allowed; "
                                         r"expected a list of items each a number >= 1"),
        ({"logger__backends": ["csv", "tensorboard"]}, r"logger\.backends=\['csv', 'tensorboard'\] is not allowed; "
                                                      r"expected a list of items each one of \['csv', 'wandb'\]"),
        ({"optim__fused": "yes"}, r"optim\.fused='yes' is unknown; expected one of \['auto', True, False\]"),
        ({"hcg__max_index_points": "most"}, r"hcg\.max_index_points='most' is not allowed; "
                                                 r"expected a number >= 1 or 'all'"),
        ({"trainer__batch_size": 5000}, r"trainer\.batch_size=5000 is larger than replay\.size=1000"),
        ({"trainer__updates_per_cycle": -1}, r"trainer\.updates_per_cycle=-1 is not allowed; expected a number >= 0"),
        ({"optim__gamma": 1.5}, r"optim\.gamma=1\.5 is not allowed; expected a number > 0 and < 1"),
        ({"replay__size": 10}, r"replay\.size=10 must hold at least one episode"),
        ({"model__goal_input": "relatve"}, r"model\.goal_input='relatve' is unknown; expected one of"),
        ({"hcg__bound_mode": "min"}, r"hcg\.bound_mode='min' is unknown; expected one of \['replace', 'max'\]"),
        ({"hcg__neighbour_dtype": "fp16"}, r"hcg\.neighbour_dtype='fp16' is unknown"),
        ({"hcg__bound_values": "some"},
         r"hcg\.bound_values='some' is unknown; expected one of \['unfamiliar', 'all'\]"),
        ({"env__num_workers": 2, "trainer__episodes_per_cycle": 3},
         r"episodes_per_cycle=3 must be a multiple of env\.num_workers=2"),
        ({"env__name": "Pendulum-v1"}, r"env\.name='Pendulum-v1'.*expected observation keys"),
        ({"env__name": "NoSuchTask-v9"}, r"env\.name='NoSuchTask-v9'.*FetchPush-v4"),
    ],
)
def test_bad_config_names_the_field(over, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate_config(_cfg(**over))


def test_good_config_passes():
    validate_config(_cfg())


TASKS = ["FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4",
         "HandManipulateBlockRotateXYZ-v1", "HandManipulateEgg-v1", "HandManipulatePen-v1"]
KINDS = {"her": "HERSampler", "hcg": "HCGSampler", "ebp": "EBPSampler", "cher": "CHERSampler"}


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("kind", list(KINDS))
def test_every_method_runs_on_every_task_through_the_same_code(kind, task):
    if kind == "ebp" and task == "FetchReach-v4":
        pytest.skip("EBP has no energy for FetchReach (no object): refused, see the test below")
    from torchrl_hcg.trainers import build_trainer

    cfg = {"env": {"name": task}, "replay": {"kind": kind, "size": 5000},
           "model": {"hidden": [16, 16]}, "hcg": {"rebuild_every": 2, "num_clusters": 4},
           "trainer": {"epochs": 1, "cycles_per_epoch": 2, "updates_per_cycle": 2, "batch_size": 16,
                       "test_episodes": 1}}
    trainer = build_trainer(cfg)
    assert type(trainer.replay_buffer.sampler).__name__ == KINDS[kind]
    history = trainer.train()
    T = 100 if task.startswith("Hand") else 50
    assert trainer.horizon == T and history[-1]["env_steps"] == 2 * 2 * T and history[-1]["grad_steps"] == 4
    assert trainer.loss.gamma == pytest.approx(1 - 1 / T)
    if kind == "hcg":
        # relative goals of 3-d positions, or of 7-d (position + quaternion) Hand goals
        assert trainer.hooks[0].index.num_points > 0
    trainer.collector.shutdown()


def test_ebp_on_fetch_reach_names_the_field():
    with pytest.raises(ValueError, match=r"replay\.kind='ebp' with env\.name='FetchReach-v4'"):
        from torchrl_hcg.trainers import build_trainer

        build_trainer({"env": {"name": "FetchReach-v4"}, "replay": {"kind": "ebp", "size": 5000}})


def test_ebp_on_a_task_without_energy_names_the_field():
    with pytest.raises(ValueError, match=r"replay\.kind='ebp' with env\.name='PointMassGoal-v0'"):
        from torchrl_hcg.trainers import build_trainer

        build_trainer({"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "ebp", "size": 1000}})


def test_ebp_include_first_reaches_the_energy():
    import torch

    from torchrl_hcg.trainers import build_trainer

    # an object lifted by 0.04 at the first step, then at rest: E_1 = 9.81 * 0.04 + 0.5 * 1^2
    ag = torch.zeros(1, 4, 3)
    ag[0, 1:, 2] = 0.04
    for include_first, expected in ((None, 0.5), (True, 0.5), (False, 0.0)):
        cfg = {"env": {"name": "FetchPush-v4"}, "replay": {"kind": "ebp", "size": 500}, "model": {"hidden": [8]}}
        if include_first is not None:
            cfg["ebp"] = {"include_first": include_first}
        trainer = build_trainer(cfg)
        try:
            # E_1 = 0.3924 + 0.5 = 0.8924 -> clipped to 0.5; E_2 - E_1 < 0, E_3 - E_2 = 0
            assert trainer.replay_buffer.sampler.compute_energy(ag).item() == pytest.approx(expected, abs=1e-6)
        finally:
            trainer.collector.shutdown()


def test_cher_selection_options_reach_the_sampler():
    from torchrl_hcg.trainers import build_trainer

    cher = {"num_neighbours": 1, "symmetric": False, "self_similarity": False, "subset_size": 3}
    trainer = build_trainer({"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "cher", "size": 1000},
                             "model": {"hidden": [8]}, "cher": cher})
    try:
        sampler = trainer.replay_buffer.sampler
        assert {key: getattr(sampler, key) for key in cher} == cher
        default = build_trainer({"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "cher", "size": 1000},
                                 "model": {"hidden": [8]}})
        s = default.replay_buffer.sampler
        default.collector.shutdown()
        assert (s.num_neighbours, s.symmetric, s.self_similarity, s.subset_size) == (5, True, True, None)
    finally:
        trainer.collector.shutdown()


@pytest.mark.parametrize("native, expected", [(False, "float32"), (True, "bfloat16")])
def test_auto_neighbour_dtype_reaches_the_loss(monkeypatch, native, expected):
    import torch

    import torchrl_hcg.objectives.hcg as hcg_loss
    from torchrl_hcg.trainers import build_trainer

    monkeypatch.setattr(hcg_loss, "native_bf16", lambda: native)
    cfg = {"env": {"name": "PointMassGoal-v0"}, "replay": {"kind": "hcg", "size": 1000}, "model": {"hidden": [8]}}
    trainer = build_trainer(cfg)  # hcg.neighbour_dtype unset: "auto"
    try:
        assert trainer.loss.neighbour_dtype is getattr(torch, expected)
    finally:
        trainer.collector.shutdown()
    cfg["hcg"] = {"neighbour_dtype": "float32"}
    trainer = build_trainer(cfg)
    try:
        assert trainer.loss.neighbour_dtype is torch.float32
    finally:
        trainer.collector.shutdown()


def test_balanced_state_weight_is_sqrt_of_goal_over_state_dims():
    from torchrl_hcg.trainers import build_trainer

    cfg = _cfg(replay__kind="hcg", hcg__state_weight="balanced", model__hidden=[16], trainer__cycles_per_epoch=1,
               trainer__updates_per_cycle=1, trainer__batch_size=16, trainer__test_episodes=1)
    trainer = build_trainer(cfg)
    try:  # point mass: 4-d state, 2-d goal
        assert trainer.hooks[0].index.index.state_weight == pytest.approx((2 / 4) ** 0.5)
    finally:
        trainer.collector.shutdown()
    with pytest.raises(ValueError, match=r"hcg\.state_weight='equal' is not allowed; "
                                         r"expected a number >= 0 or 'balanced'"):
        validate_config(_cfg(hcg__state_weight="equal"))


@pytest.mark.parametrize("hcg, expected", [({}, 0.2), ({"lipschitz": 2.0, "radius": 0.5}, 1.0), ({"eps2": 0.7}, 0.7)])
def test_eps2_is_tied_to_eq5_unless_given(hcg, expected):
    """hcg.eps2=null (the default): eps2 = 1/(L*eps1), so F <= eps2 flags a state exactly when a
    neighbour's value differs by at least L*eps1 (Eq. 5 allows less inside the radius)."""
    from torchrl_hcg.trainers import build_trainer

    cfg = _cfg(replay__kind="hcg", model__hidden=[8], trainer__updates_per_cycle=1, trainer__cycles_per_epoch=1)
    cfg["hcg"] = {**cfg.get("hcg", {}), **hcg}
    trainer = build_trainer(cfg)
    try:
        assert trainer.loss.value_estimator.eps2 == pytest.approx(expected)
    finally:
        trainer.collector.shutdown()


@pytest.mark.parametrize("value", ["unfamiliar", "all"])
def test_bound_values_reaches_the_estimator(value):
    from torchrl_hcg.trainers import build_trainer

    cfg = _cfg(replay__kind="hcg", model__hidden=[8], trainer__updates_per_cycle=1, trainer__cycles_per_epoch=1)
    cfg["hcg"] = {**cfg.get("hcg", {}), "bound_values": value}
    trainer = build_trainer(cfg)
    try:
        assert trainer.loss.value_estimator.bound_values == trainer.loss.bound_values == value
    finally:
        trainer.collector.shutdown()


def test_tied_eps2_needs_a_lipschitz_span():
    with pytest.raises(ValueError, match=r"hcg\.eps2=null ties eps2 to 1/\(L\*eps1\), undefined for hcg\.lipschitz=0"):
        validate_config(_cfg(replay__kind="hcg", hcg__lipschitz=0.0))
    validate_config(_cfg(replay__kind="hcg", hcg__lipschitz=0.0, hcg__eps2=1.0))  # a number: as given


def test_diagnose_every_needs_the_bound_off():
    with pytest.raises(ValueError, match=r"hcg\.diagnose_every=50 needs hcg\.lower_bound=false .*allows 1"):
        validate_config(_cfg(replay__kind="hcg", hcg__diagnose_every=50))
    with pytest.raises(ValueError, match=r"hcg\.diagnose_every=0 is not allowed; expected a number >= 1"):
        validate_config(_cfg(replay__kind="hcg", hcg__lower_bound=False, hcg__diagnose_every=0))
    validate_config(_cfg(replay__kind="hcg", hcg__lower_bound=False, hcg__diagnose_every=50))


@pytest.mark.parametrize("kind", ["ebp", "cher"])
def test_actual_goals_are_refused_outside_her_and_hcg(kind):
    cfg = _cfg(replay__kind=kind, replay__actual_fraction=0.5, env__name="FetchPush-v4")
    with pytest.raises(ValueError, match=r"replay\.actual_fraction=0\.5 applies to replay\.kind=her and hcg only; "
                                         rf"replay\.kind='{kind}' allows 0"):
        validate_config(cfg)


def test_actual_goals_under_hcg_are_wired_and_refused_with_the_pool():
    """HCG takes replay.actual_fraction / actual_warm_up into its sampler (with the curriculum)
    or into the HER sampler that replaces it (hcg.curriculum=false); the pool refuses them."""
    for curriculum, cls in ((True, HCGSampler), (False, HERSampler)):
        cfg = _cfg(replay__kind="hcg", replay__actual_fraction=0.5, replay__actual_warm_up=300,
                   hcg__curriculum=curriculum)
        trainer = build_trainer(cfg)
        try:
            sampler = trainer.replay_buffer.sampler
            assert type(sampler) is cls and sampler.actual_fraction == 0.5 and sampler.actual_warm_up == 300
        finally:
            trainer.collector.shutdown()
    cfg = _cfg(replay__kind="hcg", replay__actual_fraction=0.5, hcg__candidate_pool="pool")
    with pytest.raises(ValueError, match=r"replay\.actual_fraction=0\.5 needs hcg\.candidate_pool=future"):
        validate_config(cfg)
