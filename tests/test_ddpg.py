"""tests for torchrl_hcg.objectives.ddpg"""
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from torchrl_hcg.modules import make_goal_actor_critic
from torchrl_hcg.objectives import GoalDDPGLoss


def _batch(n=8, reward=-1.0):
    torch.manual_seed(0)
    obs = {"observation": torch.randn(n, 4), "desired_goal": torch.randn(n, 2), "achieved_goal": torch.randn(n, 2)}
    nxt = {k: v + 0.1 for k, v in obs.items()}
    return TensorDict(
        {
            **obs,
            "action": torch.rand(n, 2) * 2 - 1,
            "next": {
                **nxt,
                "reward": torch.full((n, 1), reward),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _constant_critic(loss, value):
    last = [m for m in loss.value_network.module.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)
    # targets follow their own copy of the parameters: move them too
    loss.target_value_network_params.apply(lambda x: x, inplace=True)
    SoftUpdate(loss, eps=0.0).step()  # eps 0: target <- online


@pytest.mark.parametrize(
    "q, reward, expected",
    [
        (-10.0, -1.0, -1.0 + 0.9 * -10.0),  # inside the bounds: r + γ Q'
        (5.0, 0.0, 0.0),  # r + γ·5 = 4.5 clipped to the upper bound 0
        (-100.0, -1.0, -10.0),  # -1 - 90 clipped to -1/(1-γ) = -10
    ],
)
def test_target_is_clipped_td0(q, reward, expected):
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, gamma=0.9)
    _constant_critic(loss, q)
    target, _ = loss.value_target(_batch(reward=reward))
    assert torch.allclose(target, torch.full_like(target, expected))


def test_no_clipping_when_disabled():
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, gamma=0.9, clip_return=False)
    _constant_critic(loss, 5.0)
    target, _ = loss.value_target(_batch(reward=0.0))
    assert torch.allclose(target, torch.full_like(target, 4.5))


def test_actor_loss_penalty_and_gradient_separation():
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,), max_action=2.0)
    loss = GoalDDPGLoss(actor, critic, gamma=0.9, action_l2=0.5, max_action=2.0)
    td = _batch()
    out = loss(td)
    with torch.no_grad():
        a = actor(td.clone())["action"]
        q = critic(actor(td.clone()))["state_action_value"].squeeze(-1)
    assert out["loss_actor"].item() == pytest.approx((-q.mean() + 0.5 * (a / 2.0).square().mean()).item(), rel=1e-5)
    out["loss_actor"].backward()
    assert all(p.grad is None for p in critic.parameters())  # the actor loss never moves the critic
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_value_loss_is_mse_to_target():
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, gamma=0.98)
    td = _batch()
    target, _ = loss.value_target(td)
    pred = critic(td.clone())["state_action_value"].squeeze(-1)
    assert loss(td)["loss_value"].item() == pytest.approx((pred - target).square().mean().item(), rel=1e-5)


def test_polyak_moves_parameters_and_shares_normaliser():
    actor, critic, norm = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic)
    upd = SoftUpdate(loss, eps=0.95)
    key = ("module", "mlp", "0", "weight")
    before = loss.target_actor_network_params[key].clone()
    with torch.no_grad():
        actor.module.mlp[0].weight.add_(1.0)
    upd.step()
    online = loss.actor_network_params[key]
    assert torch.allclose(loss.target_actor_network_params[key], 0.95 * before + 0.05 * online, atol=1e-6)
    norm.update(torch.randn(10, 4) + 7, torch.randn(10, 2), torch.randn(10, 2))
    # the target networks normalise with the same (current) statistics
    assert torch.equal(loss.target_actor_network_params["module", "normalizer", "obs", "mean"], norm.obs.mean)
    assert torch.equal(loss.target_value_network_params["module", "normalizer", "obs", "mean"], norm.obs.mean)


def test_fast_path_equals_torchrl_functional_path():
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic)
    td = _batch()
    fast = loss(td.clone())
    loss._fast = False
    slow = loss(td.clone())
    for k in ("loss_actor", "loss_value", "target_value"):
        assert torch.allclose(fast[k], slow[k], atol=1e-6), k


def test_bad_hyperparameters():
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    with pytest.raises(ValueError, match="gamma"):
        GoalDDPGLoss(actor, critic, gamma=1.0)
    with pytest.raises(ValueError, match="action_l2"):
        GoalDDPGLoss(actor, critic, action_l2=-1)


def test_bf16_precision_keeps_fast_and_generic_paths_equal_and_outputs_fp32():
    actor, critic, _ = make_goal_actor_critic(4, 2, 2, hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, matmul_dtype=torch.bfloat16)
    td = _batch()
    fast = loss(td.clone())
    loss._fast = False
    slow = loss(td.clone())
    for k in ("loss_actor", "loss_value", "target_value", "pred_value"):
        assert fast[k].dtype == torch.float32, k
        assert torch.allclose(fast[k], slow[k], atol=1e-6), k
    assert all(p.dtype == torch.float32 for p in loss.parameters())
