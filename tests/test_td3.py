"""HCG's Eq. 6 target serves any TorchRL value loss: TorchRL's own TD3Loss with
HCGValueEstimator on PointMassGoal-v0 (the README's composition, with TD3 instead of DDPG)."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_hcg.data import HCGSampler, HCGUpdater, HERRelabel, NeighbourIndex, RelativeGoal, ReplayNeighbourIndex
from torchrl_hcg.envs import make_goal_env, make_reward_fn
from torchrl_hcg.modules import GaussianEpsilonExploration, make_goal_actor_critic
from torchrl_hcg.objectives import HCGValueEstimator, TargetQValues

# an easy point mass: goal radius 0.1, steps of up to 0.2, 20 steps an episode
EASY = {"tolerance": 0.1, "action_scale": 0.2, "max_episode_steps": 20}


class TD3HCG:
    """TorchRL's TD3Loss whose value estimator is HCG's Eq. 6, on a stock TorchRL buffer with
    HCGSampler, driven by HCGUpdater (no project loss or trainer)."""

    def __init__(self, seed: int = 0, episodes: int = 4, eps2: float = 20.0) -> None:
        torch.manual_seed(seed)
        self.env = make_goal_env("PointMassGoal-v0", seed=seed, batch_size=[episodes], **EASY)
        self.eval_env = make_goal_env("PointMassGoal-v0", seed=seed + 1, batch_size=[50], **EASY)
        self.T = T = self.env.horizon
        # the normaliser is left at its identity: TD3Loss clones buffers into its target and twin
        # critics, so running statistics would not reach them (GoalDDPGLoss shares them instead)
        actor, critic, normalizer = make_goal_actor_critic(4, 2, 2, hidden=(64, 64))
        self.actor = actor
        self.explore = TensorDictSequential(actor, GaussianEpsilonExploration(noise_eps=0.2, random_eps=0.3))
        self.index = ReplayNeighbourIndex(normalizer, NeighbourIndex(num_clusters=8, seed=seed))
        sampler = HCGSampler(self.index)
        self.rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(20_000, ndim=2),
            sampler=sampler,
            transform=Compose(HERRelabel(make_reward_fn("PointMassGoal-v0", **EASY), sampler=sampler), RelativeGoal()),
            dim_extend=0,
            batch_size=256,
            generator=torch.Generator().manual_seed(seed),
        )
        self.loss = loss = TD3Loss(actor, critic, bounds=(-1.0, 1.0), loss_function="l2")
        # Eq. 6 with TD3's target networks (the neighbours' values: the minimum of the twin critics)
        self.estimator = HCGValueEstimator(
            gamma=1 - 1 / T, index=self.index, eps2=eps2, lipschitz=5.0,
            target_values=TargetQValues(loss.actor_network, loss.qvalue_network, loss.target_actor_network_params,
                                        loss.target_qvalue_network_params),
        )
        loss.make_value_estimator(self.estimator)
        self.updater = SoftUpdate(loss, eps=0.95)
        self.actor_optim = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
        self.critic_optim = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
        self.hcg = HCGUpdater(self.rb, self.estimator, rebuild_every=8, curriculum_every=2)
        self.steps = 0
        self.replaced: list[float] = []

    @torch.no_grad()
    def evaluate(self) -> tuple[float, float]:
        """Mean return and final-step success of 50 deterministic episodes."""
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            roll = self.eval_env.rollout(self.T, self.actor)
        return roll["next", "reward"].sum(-2).mean().item(), roll["next", "is_success"][:, -1].float().mean().item()

    def cycle(self, updates: int = 40) -> None:
        with torch.no_grad():
            episodes = self.env.rollout(self.T, self.explore)  # [episodes, T]
        self.rb.extend(episodes)
        self.hcg.after_extend(episodes)
        for _ in range(updates):
            out = self.loss(self.rb.sample())
            self.critic_optim.zero_grad()
            self.actor_optim.zero_grad()
            (out["loss_qvalue"] + out["loss_actor"]).backward()  # the actor loss sees detached critics
            self.critic_optim.step()
            if self.steps % 2 == 0:  # TD3's delayed policy update
                self.actor_optim.step()
            self.steps += 1
            self.replaced.append(float(self.estimator.diagnostics()["hcg/replaced_fraction"]))
        self.updater.step()
        self.hcg.after_update()


def test_td3_uses_the_eq6_target():
    run = TD3HCG(eps2=1e9)  # every next state with neighbours is unfamiliar: the bound replaces its value
    for _ in range(3):
        run.cycle(updates=10)
    assert run.loss.value_estimator is run.estimator and run.index.num_points > 0
    batch = run.rb.sample()
    out = run.loss(batch)
    terms = run.estimator.last_terms
    # the estimator started from TD3's own next value (the twin-critic minimum, with target policy noise)
    assert torch.equal(terms["q_policy"], out["next_state_value"])
    # and TD3 regressed on clip(r + γ·V(s')) with V(s') from Eq. 6
    gamma, (low, high) = float(run.estimator.gamma), run.estimator.bounds
    expected = (batch["next", "reward"].squeeze(-1) + gamma * terms["value"]).clamp(low, high)
    assert torch.allclose(out["target_value"], expected, atol=1e-6)
    replaced = terms["replaced"]
    assert torch.equal(replaced, terms["has_neighbours"]) and bool(replaced.any())
    assert torch.allclose(terms["value"][replaced], terms["bound"][replaced])
    assert "td_error" in batch  # TD3's priorities, for a PrioritizedSampler

    # the bound recomputed here, from the index's raw neighbours and TD3's own target twin critics:
    # max_i [min_j Q'_j(s^i, g^i, a^i) - L d_i] over valid neighbours (Eq. 6's second case)
    nb = run.index.query(batch["next"], gather=True)
    mask, dist = nb["mask"], nb["distance"]
    points = nb.select(*run.loss.qvalue_network.in_keys, strict=False)
    critic, params = run.loss.qvalue_network, run.loss.target_qvalue_network_params
    with torch.no_grad():
        twins = []
        for j in range(params.shape[0]):
            with params[j].to_module(critic):
                twins.append(critic(points.reshape(-1).copy())["state_action_value"].reshape(mask.shape))
        q_a = torch.stack(twins).amin(0)
    by_hand = (q_a - run.estimator.lipschitz * dist).masked_fill(~mask, float("-inf")).amax(-1)
    assert params.shape[0] == 2 and torch.equal(mask.any(-1), terms["has_neighbours"])
    assert torch.allclose(by_hand[replaced], terms["bound"][replaced], atol=1e-5)
    assert torch.isinf(terms["bound"][~terms["has_neighbours"]]).all()


@pytest.mark.slow
def test_td3_with_the_eq6_target_learns_point_mass():
    run = TD3HCG()
    start_return, start_success = run.evaluate()
    evals = []
    for _ in range(36):  # ~25 s on one core
        run.cycle()
        evals.append(run.evaluate())
    late_return = sum(r for r, _ in evals[-3:]) / 3
    assert start_success == 0.0 and start_return == pytest.approx(-20.0)
    assert late_return > start_return + 5.0, evals
    assert max(s for _, s in evals[-3:]) >= 0.4, evals
    assert max(run.replaced) > 0.1, "the bound acted"
