"""tests for the evaluation of torchrl_hcg.trainers (batched envs, the same episodes for every
method and seed, success at the last step and at any step)"""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv

from torchrl_hcg.envs import make_goal_env
from torchrl_hcg.trainers import build_trainer, validate_config
from torchrl_hcg.trainers.ddpg import evaluate_episodes


def _cfg(seed=0, kind="her", **trainer):
    return {"seed": seed, "env": {"name": "PointMassGoal-v0"}, "replay": {"kind": kind, "size": 2000},
            "model": {"hidden": [16]},
            "trainer": {"epochs": 1, "cycles_per_epoch": 1, "updates_per_cycle": 1, "batch_size": 16,
                        "test_episodes": 8, "eval_envs": 4, "eval_seed": 7, **trainer}}


def _eval_goals(trainer) -> torch.Tensor:
    """The desired goals of the evaluation episodes the trainer would play next."""
    goals = []
    trainer.eval_env.set_seed(trainer.eval_seed)
    for _ in range(trainer.config.test_episodes // 4):
        goals.append(trainer.eval_env.reset()["desired_goal"])
    return torch.cat(goals)


def test_same_evaluation_episodes_for_every_seed_method_and_evaluation():
    a = build_trainer(_cfg(seed=0))
    b = build_trainer(_cfg(seed=1, kind="cher"))
    try:
        ga, gb = _eval_goals(a), _eval_goals(b)
        assert ga.shape == (8, 2)
        assert torch.equal(ga, gb)
        assert len({tuple(g.tolist()) for g in ga}) == 8  # 8 different episodes, not one repeated
        first, second = a.evaluate(), a.evaluate()
        assert first == second  # same policy, same episodes
    finally:
        a.collector.shutdown()
        b.collector.shutdown()


def test_without_eval_seed_the_episodes_run_on():
    trainer = build_trainer(_cfg(eval_seed=None, eval_envs=1, test_episodes=2))
    try:
        g1 = trainer.eval_env.reset()["desired_goal"].clone()
        g2 = trainer.eval_env.reset()["desired_goal"].clone()
        assert not torch.equal(g1, g2)
    finally:
        trainer.collector.shutdown()


def _oracle(td: TensorDict) -> TensorDict:
    # the point mass moves by action_scale (0.15) * action: steer straight at the goal
    return td.set("action", ((td["desired_goal"] - td["achieved_goal"]) / 0.15).clamp(-1, 1))


def _wander(td: TensorDict) -> TensorDict:
    # reach the goal half way, then leave it: success at some step, never at the last
    step = td["step_count"].float()
    toward = ((td["desired_goal"] - td["achieved_goal"]) / 0.15).clamp(-1, 1)
    away = torch.where(td["achieved_goal"] > 0, -1.0, 1.0)  # 0.15 a step: out of the 0.05 radius
    return td.set("action", torch.where(step < 20, toward, away))


@pytest.mark.parametrize("width", [1, 4])
def test_success_at_the_last_step_and_at_any_step(width):
    env = SerialEnv(width, lambda: make_goal_env("PointMassGoal-v0", seed=3)) if width > 1 else \
        make_goal_env("PointMassGoal-v0", seed=3)
    try:
        oracle = evaluate_episodes(env, _oracle, 25, 8)
        assert oracle["eval/success_rate"] == 1.0 and oracle["eval/success_any"] == 1.0
        wander = evaluate_episodes(env, _wander, 25, 8)
        assert wander["eval/success_any"] == 1.0
        assert wander["eval/success_rate"] < 1.0
        assert wander["eval/return"] > -25.0
    finally:
        if not env.is_closed:
            env.close()


def test_episodes_must_fill_the_batched_envs():
    env = SerialEnv(4, lambda: make_goal_env("PointMassGoal-v0", seed=0))
    try:
        with pytest.raises(ValueError, match="not a multiple of the 4 evaluation envs"):
            evaluate_episodes(env, _oracle, 25, 6)
    finally:
        if not env.is_closed:
            env.close()


@pytest.mark.parametrize(
    "trainer, pattern",
    [
        ({"test_episodes": 10, "eval_envs": 4},
         r"trainer\.test_episodes=10 must be a multiple of trainer\.eval_envs=4"),
        ({"eval_envs": 0}, r"trainer\.eval_envs=0 is not allowed; expected a number >= 1"),
        ({"eval_seed": -1}, r"trainer\.eval_seed=-1 is not allowed; expected a number >= 0"),
    ],
)
def test_bad_evaluation_config_names_the_field(trainer, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate_config(_cfg(**trainer))
