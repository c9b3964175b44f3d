"""Collection: the lean goal env against the GymEnv composition, batched envs, the collector policy."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import Compose, DoubleToFloat, GymEnv, StepCounter, TransformedEnv

from torchrl_hcg.envs import GoalGymEnv, make_goal_env
from torchrl_hcg.envs.goal_env import _ensure_registered, _IsSuccessReader, _seed_chain
from torchrl_hcg.modules import GaussianEpsilonExploration
from torchrl_hcg.trainers import build_trainer
from torchrl_hcg.trainers.builder import _DirectPolicy, make_collector, validate_config

T = 50


def _gym_composition(env_id: str, seed: int) -> TransformedEnv:
    """What make_goal_env built before GoalGymEnv (and still builds with from_pixels)."""
    _ensure_registered()
    base = GymEnv(env_id, max_episode_steps=T, device="cpu")
    base.set_info_dict_reader(_IsSuccessReader())
    env = TransformedEnv(base, Compose(DoubleToFloat(), StepCounter(max_steps=T)))
    env.set_seed(seed)
    return env


def _replay(env, actions: torch.Tensor) -> TensorDict:
    it = iter(actions)
    return env.rollout(actions.shape[0], lambda td: td.set("action", next(it)), break_when_any_done=False)


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "FetchReach-v4"])
def test_goal_gym_env_equals_gym_env_composition(env_id):
    ref, env = _gym_composition(env_id, 3), make_goal_env(env_id, seed=3)
    assert isinstance(env, GoalGymEnv)
    for spec in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        assert getattr(env, spec) == getattr(ref, spec), spec
    assert env.set_seed(7) == ref.set_seed(7)
    actions = torch.rand(T + 10, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    a, b = _replay(ref, actions), _replay(env, actions)  # crosses the reset at T
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
    ref.close()
    env.close()


def test_batched_env_rows_are_the_seeded_single_envs():
    n, seed = 3, 11
    env = make_goal_env("FetchReach-v4", seed=seed, num_envs=n)
    assert env.batch_size == torch.Size([n])
    assert env.set_seed(seed) == _seed_chain(seed, n + 1)[-1]
    actions = torch.rand(T + 5, n, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    td = _replay(env, actions)  # [n, T + 5]
    assert td.shape == torch.Size([n, T + 5])
    # every env truncates at T together and restarts at step 0
    assert td["next", "truncated"][:, T - 1].all() and not td["next", "truncated"][:, : T - 1].any()
    assert (td["step_count"][:, T] == 0).all()
    for i, s in enumerate(_seed_chain(seed, n)):
        single = make_goal_env("FetchReach-v4", seed=s)
        single.set_seed(s)
        row = _replay(single, actions[:, i])
        assert torch.equal(row["next", "observation"], td["next", "observation"][i])
        assert torch.equal(row["desired_goal"], td["desired_goal"][i])
        single.close()
    env.close()


def test_batched_env_partial_reset_keeps_the_others():
    env = make_goal_env("FetchReach-v4", seed=0, num_envs=2)
    td = env.reset()
    td["action"] = torch.full((2, 4), 0.5)
    nxt = env.step(td)["next"]
    out = env.reset(nxt.clone().set("_reset", torch.tensor([[True], [False]])))
    assert out["step_count"].squeeze(-1).tolist() == [0, 1]
    assert torch.equal(out["observation"][1], nxt["observation"][1])
    env.close()


def _behaviour(seed: int = 0):
    torch.manual_seed(seed)
    net = TensorDictModule(torch.nn.Linear(16, 4), ["observation"], ["action"])
    return TensorDictSequential(net, GaussianEpsilonExploration(0.2, 0.3))


def test_direct_policy_same_actions_and_draws():
    policy = _behaviour()
    td = TensorDict({"observation": torch.randn(5, 16)}, [5])
    torch.manual_seed(1)
    a = policy(td.clone())["action"]
    torch.manual_seed(1)
    b = _DirectPolicy(policy)(td.clone())["action"]
    assert torch.equal(a, b)


def test_make_collector_batched_env_whole_episodes():
    env_fn = lambda: make_goal_env("FetchReach-v4", seed=0, num_envs=2)  # noqa: E731
    policy = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 4), ["observation"], ["action"])
    collector = make_collector(env_fn, policy, frames_per_batch=4 * T, num_workers=1, seed=0)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == torch.Size([2, 2 * T])
    eps = batch.reshape(-1).reshape(4, T)
    assert (eps["step_count"][:, 0] == 0).all() and eps["next", "truncated"][:, -1].all()


def _cfg(**env):
    return {"env": {"name": "FetchReach-v4", **env}, "replay": {"kind": "her", "size": 5000},
            "model": {"hidden": [32]},
            "trainer": {"episodes_per_cycle": 4, "updates_per_cycle": 1, "batch_size": 16, "test_episodes": 1,
                        "checkpoint_every": 0}}


def test_trainer_with_envs_per_worker_collects_aligned_episodes():
    trainer = build_trainer(_cfg(envs_per_worker=2))
    try:
        assert isinstance(trainer.collector.policy, _DirectPolicy)
        eps = trainer.collect()  # split_episodes checks the alignment
        assert eps.shape == torch.Size([4, T])
        assert (eps["step_count"][:, 0] == 0).all()
        # the two envs of the worker play different goals
        assert not torch.equal(eps["desired_goal"][0, 0], eps["desired_goal"][2, 0])
        assert trainer.counters.env_steps == 4 * T
    finally:
        trainer.collector.shutdown()


@pytest.mark.parametrize(
    ("env", "match"),
    [
        ({"envs_per_worker": 0}, r"env\.envs_per_worker=0 is not allowed; expected a number >= 1"),
        ({"envs_per_worker": 1.5}, r"Config field env\.envs_per_worker: Value '1\.5' of type 'float' "
                                   r"could not be converted to Integer"),
        ({"envs_per_worker": 3}, r"env\.envs_per_worker=3: trainer\.episodes_per_cycle=4 must be a multiple"),
        ({"envs_per_worker": 4, "num_workers": 2}, r"num_workers \* env\.envs_per_worker = 8"),
    ],
)
def test_validate_envs_per_worker(env, match):
    with pytest.raises(ValueError, match=match):
        validate_config(_cfg(**env))


@pytest.mark.parametrize(("collection", "expected"), [("sync", 2), ("overlap", 1)])
def test_learner_keeps_its_threads_beside_synchronous_workers(collection, expected):
    """MultiSyncCollector lowers this process to max(1, threads - workers); in the synchronous
    loop the workers wait while the learner trains, so build_trainer keeps cfg.threads there
    (scale=paper: threads 2 beside 2 workers trained on one thread before)."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    cfg = _cfg(num_workers=2, collection=collection)
    cfg["threads"] = 2
    trainer = build_trainer(cfg)
    try:
        trainer.collect()
        assert torch.get_num_threads() == expected
    finally:
        trainer.collector.shutdown()
        torch.set_num_threads(before)
