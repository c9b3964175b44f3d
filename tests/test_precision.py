"""tests for the update's precision, fused Adam, block sampling and compile options"""
import pytest
import torch
from tensordict import TensorDict

from torchrl_hcg.modules import make_goal_actor_critic
from torchrl_hcg.objectives import GoalDDPGLoss
from torchrl_hcg.objectives.ddpg import PRECISIONS, resolve_precision
from torchrl_hcg.objectives.hcg import native_bf16
from torchrl_hcg.trainers import build_trainer

OBS, GOAL, ACT = 25, 3, 4  # FetchPush-v4 sizes


def _fixed_batch(n=1024, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {
        "observation": torch.randn(n, OBS, generator=g),
        "desired_goal": torch.randn(n, GOAL, generator=g),
        "achieved_goal": torch.randn(n, GOAL, generator=g),
    }
    nxt = {k: v + 0.05 * torch.randn(v.shape, generator=g) for k, v in obs.items()}
    return TensorDict(
        {
            **obs,
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            "next": {
                **nxt,
                "reward": -(torch.rand(n, 1, generator=g) < 0.7).float(),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _loss(seed=0):
    """Baselines-sized networks (3x256) whose Q spans the clipped return range [-50, 0]."""
    torch.manual_seed(seed)
    actor, critic, _ = make_goal_actor_critic(OBS, GOAL, ACT, hidden=(256, 256, 256))
    last = [m for m in critic.module.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(300.0)  # Q ~ -25 +- 8, as a critic part-way through training
        last.bias.fill_(-25.0)
    return GoalDDPGLoss(actor, critic, gamma=0.98)


def _q_terms(loss, td):
    with torch.no_grad():
        q = loss.call_net("value", td).squeeze(-1)
        target, _ = loss.value_target(td)
        actor_q = loss.loss_actor(td)[1]["actor_q"]
    return q, target, actor_q


def test_resolve_precision():
    assert resolve_precision("fp32") is torch.float32
    assert resolve_precision("bf16") is torch.bfloat16
    assert resolve_precision("auto") is (torch.bfloat16 if native_bf16() else torch.float32)
    assert PRECISIONS == ("fp32", "bf16", "auto")
    with pytest.raises(ValueError, match="precision='fp16' is unknown"):
        resolve_precision("fp16")
    loss = _loss()
    with pytest.raises(ValueError, match="matmul_dtype"):
        loss.set_precision(torch.float16)


def test_fp32_precision_is_exactly_the_default_path():
    loss, td = _loss(), _fixed_batch(64)
    ref = loss(td.clone())
    loss.set_precision(torch.bfloat16)
    loss.set_precision(torch.float32)
    out = loss(td.clone())
    for k in list(ref.keys()):  # a TensorDict iterates over its batch dimension
        assert torch.equal(ref[k], out[k]), k


def test_bf16_q_error_against_fp32_on_a_fixed_batch():
    """bf16 keeps 8 significant bits (relative rounding up to 2^-9 = 0.2 %): a Q near -25
    moves by up to 0.05 from the output rounding alone, and each of the four layers adds
    its own rounding of inputs and weights (the products accumulate in fp32). Measured on
    this 3x256 critic, 1024 transitions, seeds 0-2 (Intel Xeon with AMX): max |dQ| 0.27-0.29,
    mean 0.056-0.071 (0.2-0.3 % of |Q|); clipped targets max 0.23-0.26, mean 0.052-0.065;
    the actor's mean Q 0.002-0.03. The tolerances (max 0.6, mean 0.15: 1.2 % and 0.3 % of
    the return range 1/(1-gamma) = 50) leave 2x margin over those; they are noise well below
    a critic's TD error during training (0.5-2 on Fetch), but not zero: learning curves
    decide whether bf16 may be a default (benchmarks/README.md)."""
    loss, td = _loss(), _fixed_batch()
    q32, y32, aq32 = _q_terms(loss, td)
    loss.set_precision(torch.bfloat16)
    q16, y16, aq16 = _q_terms(loss, td)
    assert q16.dtype == y16.dtype == torch.float32
    assert float(q32.std()) > 5.0  # the test covers a real spread of values
    dq, dy = (q16 - q32).abs(), (y16 - y32).abs()
    assert float(dq.max()) < 0.6 and float(dq.mean()) < 0.15, (float(dq.max()), float(dq.mean()))
    assert float(dy.max()) < 0.6 and float(dy.mean()) < 0.15, (float(dy.max()), float(dy.mean()))
    assert float(dq.mean() / q32.abs().mean()) < 0.006
    assert abs(float(aq16 - aq32)) < 0.1
    assert float(y16.max()) <= 0.0 and float(y16.min()) >= -50.0  # clipping still applies in fp32


def test_bf16_gradients_point_the_same_way_and_weights_stay_fp32():
    loss, td = _loss(), _fixed_batch()
    params = [p for p in loss.parameters() if p.requires_grad]

    def grads():
        for p in params:
            p.grad = None
        out = loss(td)
        (out["loss_value"] + out["loss_actor"]).backward()
        return torch.cat([p.grad.reshape(-1) for p in params if p.grad is not None])

    g32 = grads()
    loss.set_precision(torch.bfloat16)
    g16 = grads()
    assert g16.dtype == torch.float32 and all(p.dtype == torch.float32 for p in params)
    cos = torch.nn.functional.cosine_similarity(g32, g16, dim=0)
    assert float(cos) > 0.99, float(cos)


def _cfg(**optim):
    return {
        "seed": 1,
        "env": {"name": "PointMassGoal-v0"},
        "replay": {"kind": "her", "size": 2000},
        "model": {"hidden": [32, 32]},
        "optim": optim,
        "trainer": {"epochs": 1, "cycles_per_epoch": 2, "updates_per_cycle": 3, "batch_size": 16,
                    "test_episodes": 1, "checkpoint_every": 0},
    }


def _flat(trainer):
    return torch.cat([p.detach().reshape(-1) for p in trainer.loss.parameters()])


def test_trainer_options_from_config():
    default = build_trainer(_cfg())
    assert default.loss.matmul_dtype is torch.float32
    assert not default.actor_optim.defaults.get("fused") and not default.sample_block
    bf16 = build_trainer(_cfg(precision="bf16", sample_block=True))
    assert bf16.loss.matmul_dtype is torch.bfloat16
    assert bf16.actor_optim.defaults["fused"] and bf16.critic_optim.defaults["fused"]  # fused: auto
    assert not build_trainer(_cfg(precision="bf16", fused=False)).actor_optim.defaults.get("fused")
    assert build_trainer(_cfg(fused=True)).critic_optim.defaults["fused"]
    auto = build_trainer(_cfg(precision="auto"))
    assert auto.loss.matmul_dtype is (torch.bfloat16 if native_bf16() else torch.float32)
    hist = bf16.train()
    assert hist[-1]["grad_steps"] == 6
    assert torch.isfinite(_flat(bf16)).all()


def test_explicit_defaults_are_bit_identical_to_unset_fields():
    a = build_trainer(_cfg())
    a.train()
    b = build_trainer(_cfg(precision="fp32", fused="auto", compile=False, sample_block=False))
    b.train()
    assert torch.equal(_flat(a), _flat(b))


def test_sample_block_draws_one_block_per_cycle():
    trainer = build_trainer(_cfg(sample_block=True))
    trainer.collect()
    sizes = []
    sample = trainer.replay_buffer.sample
    trainer.replay_buffer.sample = lambda n: sizes.append(n) or sample(n)
    losses = trainer.update()
    assert sizes == [3 * 16] and trainer.counters.grad_steps == 3
    assert 0.0 <= losses["relabel_fraction"] <= 1.0 and "loss_value" in losses


@pytest.mark.parametrize("every, sizes", [(None, [[80], [80]]), (2, [[32, 32, 16], [16, 32, 32]])])
def test_sample_block_prefetches_hcg_up_to_each_target_update(every, sizes):
    cfg = _cfg(sample_block=True, target_update_every=every)
    cfg["replay"]["kind"] = "hcg"
    cfg["trainer"]["updates_per_cycle"] = 5
    trainer = build_trainer(cfg)
    seen, carried = [], []
    prefetch, loss_fn = trainer.loss.prefetch, trainer.loss.forward
    trainer.loss.prefetch = lambda td: seen[-1].append(td.shape[0]) or prefetch(td)
    trainer.loss.forward = lambda td: carried.append(trainer.loss.index.is_current(td["next", "neighbours"])) \
        or loss_fn(td)
    for _ in range(2):  # the second cycle starts at grad step 5: its first segment ends at step 6
        trainer.collect()
        seen.append([])
        trainer.update()
    assert seen == sizes and trainer.counters.grad_steps == 10
    assert carried == [True] * 10  # every step read the neighbours its segment's search wrote


@pytest.mark.parametrize(
    "field, value",
    [("precision", "fp16"), ("fused", "yes"), ("compile", "maybe"), ("sample_block", "often")],
)
def test_bad_optim_fields_name_field_value_and_allowed(field, value):
    with pytest.raises(ValueError, match=rf"optim\.{field}.*{value}.*expected (one of|bool)"):
        build_trainer(_cfg(**{field: value}))
