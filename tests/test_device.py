"""tests for the learner's device (``device=``): validation, the cpu path unchanged, where tensors live.

The CUDA tests skip on a machine without CUDA; they run the same checks with ``device=cuda``.
"""
import math

import pytest
import torch
from helpers import same_history

from torchrl_hcg.objectives.ddpg import resolve_precision
from torchrl_hcg.objectives.hcg import resolve_neighbour_dtype
from torchrl_hcg.trainers import build_trainer, validate_config
from torchrl_hcg.trainers.builder import collector_devices
from torchrl_hcg.trainers.config import resolve_device

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs CUDA (torch.cuda.is_available() is False)")
no_cuda = pytest.mark.skipif(CUDA, reason="checks the refusal on a machine without CUDA")
KINDS = ["her", "hcg", "ebp", "cher"]
EASY = {"tolerance": 0.1, "action_scale": 0.2, "max_episode_steps": 20}


def _cfg(kind="her", env="PointMassGoal-v0", **top):
    cfg = {
        "seed": 0,
        "env": {"name": env, "kwargs": EASY if env == "PointMassGoal-v0" else {}},
        "replay": {"kind": kind, "size": 5000},
        "model": {"hidden": [16, 16]},
        "ebp": {"energy": "constant"},  # the point mass and FetchReach have no object energy
        "cher": {"num_candidates": 32, "num_selected": 16},
        "hcg": {"rebuild_every": 2, "curriculum_every": 1, "num_clusters": 4},
        "trainer": {"epochs": 1, "cycles_per_epoch": 3, "updates_per_cycle": 4, "batch_size": 32,
                    "test_episodes": 2, "checkpoint_every": 0},
    }
    cfg.update(top)
    return cfg


# ---------------------------------------------------------------------- validation
@pytest.mark.parametrize("value", ["tpu", "CPU", "cuda:", "cuda:x", "gpu", ""])
def test_an_unknown_device_names_the_field_and_what_is_allowed(value):
    allowed = "allowed: cpu, auto, cuda, cuda:N"
    with pytest.raises(ValueError, match=rf"Config field device='{value}' is unknown; {allowed}"):
        validate_config(_cfg(device=value))


@no_cuda
@pytest.mark.parametrize("value", ["cuda", "cuda:0"])
def test_cuda_without_a_gpu_is_refused_before_anything_is_built(value, tmp_path):
    with pytest.raises(ValueError, match=rf"Config field device='{value}': CUDA is not available "
                                         r"\(torch\.cuda\.is_available\(\) is False\); allowed: cpu, auto, cuda"):
        build_trainer(_cfg(device=value), run_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_cpu_and_auto_pass_and_resolve():
    assert validate_config(_cfg(device="cpu")).device == "cpu"
    assert validate_config(_cfg(device="auto")).device == "auto"  # resolved when built, on that machine
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")


@needs_cuda
def test_a_gpu_index_past_the_last_gpu_is_refused():
    n = torch.cuda.device_count()
    with pytest.raises(ValueError, match=rf"device='cuda:{n}': this machine has {n} CUDA device"):
        validate_config(_cfg(device=f"cuda:{n}"))


@needs_cuda
def test_a_memmap_buffer_on_a_gpu_is_refused():
    with pytest.raises(ValueError, match=r"replay\.storage='memmap' with device='cuda'"):
        validate_config({**_cfg(device="cuda"), "replay": {"kind": "her", "size": 5000, "storage": "memmap"}})


def test_device_dependent_defaults():
    """The collector gets no device arguments on the cpu (TorchRL's defaults, as before) and
    envs on the cpu with the policy and storage on a GPU; ``auto`` precisions are fp32 on a GPU."""
    assert collector_devices("cpu") == {} and collector_devices(None) == {}
    assert collector_devices("cuda:1") == {"env_device": torch.device("cpu"), "policy_device": torch.device("cuda:1"),
                                           "storing_device": torch.device("cuda:1")}
    assert resolve_precision("auto", "cuda") is torch.float32
    assert resolve_neighbour_dtype("auto", "cuda") is torch.float32
    assert resolve_neighbour_dtype("bfloat16", "cuda") is torch.bfloat16


# ---------------------------------------------------------------------- the cpu path is the run of before
def _run(cfg):
    trainer = build_trainer(cfg)
    history = trainer.train()
    params = {k: v.detach().cpu().clone() for k, v in trainer.loss.state_dict().items()}
    rows = trainer.replay_buffer.storage.shape[0]
    stored = trainer.replay_buffer.storage._storage[:rows].cpu().clone()
    timings = ("wall_time", "hcg/index_build_s")
    history = [{k: v for k, v in r.items() if not k.startswith("time/") and k not in timings} for r in history]
    trainer.collector.shutdown()
    return params, history, stored


@pytest.mark.parametrize("kind", KINDS)
def test_device_defaults_to_cpu_and_a_cpu_run_is_reproducible(kind):
    """A config without ``device`` resolves to the cpu, and the run it builds is reproduced
    bit for bit by ``device=cpu`` set explicitly: every parameter, every logged number and
    every stored step (so the device handling adds no hidden state or randomness; the two
    runs are independent builds). What this cannot show, that the
    cpu path equals the code before the device handling existed, was checked once by hand
    when it was added (equal); ``test_equivalence.py`` pins today's runs against HER."""
    without = _cfg(kind)
    assert validate_config(without).device == "cpu"
    p0, h0, s0 = _run(without)
    p1, h1, s1 = _run(_cfg(kind, device="cpu"))
    assert p0.keys() == p1.keys() and all(torch.equal(p0[k], p1[k]) for k in p0)
    assert len(h0) == 1 and same_history(h0, h1)
    assert s0.shape == s1.shape and (s0 == s1).all()


@no_cuda
def test_device_auto_without_cuda_is_the_cpu_run():
    p0, h0, _ = _run(_cfg("her"))
    p1, h1, _ = _run(_cfg("her", device="auto"))
    assert all(torch.equal(p0[k], p1[k]) for k in p0) and same_history(h0, h1)


# ---------------------------------------------------------------------- where tensors live
def _devices(tensors) -> set[torch.device]:
    return {t.device for t in tensors}


def _check_placement(trainer, device: torch.device, kind: str) -> dict:
    """Asserts that every learner tensor is on ``device`` and the envs on the cpu; returns a
    sampled batch's loss."""
    assert trainer.device == device
    assert _devices(trainer.loss.parameters()) == {device}, "parameters"
    assert _devices(trainer.loss.buffers()) == {device}, "buffers (normaliser statistics)"
    assert _devices(trainer.normalizer.buffers()) == {device}
    assert _devices(trainer.policy.parameters()) == {device}
    for optim in (trainer.actor_optim, trainer.critic_optim):
        state = [v for s in optim.state.values() for k, v in s.items() if k != "step" and torch.is_tensor(v)]
        assert _devices(state) == {device}, "Adam moments"
    storage = trainer.replay_buffer.storage._storage
    assert storage.device == device
    assert _devices(storage.values(True, True)) == {device}, "replay storage"
    batch = trainer.replay_buffer.sample()
    assert _devices(batch.values(True, True)) == {device}, "sampled (relabelled) batch"
    assert batch.get(("next", "reward")).device == device and batch.get("relative_goal").device == device
    # the envs step on the cpu
    assert trainer.eval_env.device == torch.device("cpu")
    env = getattr(trainer.collector, "env", None)
    if env is not None:
        assert env.device == torch.device("cpu")
    if kind == "hcg":
        hook = trainer.hooks[0]
        assert hook.sampler.curriculum.device == device and hook.sampler.curriculum.is_fitted
        assert _devices(hook.sampler.curriculum.state_dict()[k] for k in ("loc", "covariance_matrix")) == {device}
        assert _devices(hook.index.index.payload.values(True, True)) == {device}, "index payload"
        nb = hook.index.query(batch.get("next"))
        assert _devices(nb.values(True, True)) == {device}, "neighbour query results"
        cached = hook.loss.hcg_estimator.cached
        assert cached is None or cached.device == device
    with torch.no_grad():
        out = trainer.loss(batch)
    assert out["loss_value"].device == device and out["loss_actor"].device == device
    assert math.isfinite(out["loss_value"].item()) and math.isfinite(out["loss_actor"].item())
    return out


def _placement_run(kind: str, device: str, env: str = "PointMassGoal-v0", workers: int = 1) -> None:
    cfg = _cfg(kind, env, device=device)
    cfg["env"]["num_workers"] = workers
    trainer = build_trainer(cfg)
    history = trainer.train()
    assert all(math.isfinite(history[-1][k]) for k in ("train/loss_value", "train/loss_actor"))
    assert 0.0 <= history[-1]["eval/success_rate"] <= 1.0
    _check_placement(trainer, resolve_device(device), kind)
    trainer.collector.shutdown()


@pytest.mark.parametrize("kind", KINDS)
def test_everything_lives_on_the_learner_device_cpu(kind):
    _placement_run(kind, "cpu")


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_everything_lives_on_the_learner_device_cpu_fetch_reach(kind):
    _placement_run(kind, "cpu", "FetchReach-v4")


@needs_cuda
@pytest.mark.parametrize("kind", KINDS)
def test_cuda_point_mass(kind):
    _placement_run(kind, "cuda")


@needs_cuda
@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_cuda_fetch_reach(kind):
    _placement_run(kind, "cuda", "FetchReach-v4")


@needs_cuda
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["her", "hcg"])
def test_cuda_with_env_worker_processes(kind):
    """Two env worker processes (MultiSyncCollector): the workers' policies on the GPU, the
    envs on the cpu."""
    _placement_run(kind, "cuda", workers=2)


@needs_cuda
def test_cuda_run_collects_the_cpu_run_first_episodes():
    """The envs, their seeds and the exploration noise (cpu generators) are the cpu run's: the
    first cycle's goals are the same; after it the actions differ by the devices' rounding."""
    small = {"epochs": 1, "cycles_per_epoch": 1, "updates_per_cycle": 1, "batch_size": 32, "test_episodes": 2,
             "checkpoint_every": 0}
    goals = []
    for device in ("cpu", "cuda"):
        trainer = build_trainer({**_cfg("her", device=device), "trainer": small})
        trainer.train()
        goals.append(trainer.replay_buffer.storage._storage["desired_goal"][:2, 0].cpu())
    assert torch.equal(goals[0], goals[1])


@needs_cuda
@pytest.mark.parametrize("kind", ["her", "hcg"])
def test_a_cuda_checkpoint_resumes_on_the_cpu(tmp_path, kind):
    """A checkpoint written by a GPU run loads into a cpu trainer (``device`` is resume-safe)
    and the other way round: buffer rows, weights and normaliser equal."""
    gpu = build_trainer({**_cfg(kind, device="cuda"), "trainer": {**_cfg()["trainer"], "checkpoint_every": 1}},
                        run_dir=tmp_path)
    gpu.train()
    for device in ("cpu", "cuda"):
        resumed = build_trainer(_cfg(kind, device=device), run_dir=tmp_path)
        resumed.load_checkpoint(tmp_path)
        rows = gpu.replay_buffer.storage.shape[0]
        saved, loaded = (t.replay_buffer.storage._storage[:rows].cpu() for t in (gpu, resumed))
        assert (saved == loaded).all()
        for k, v in gpu.loss.state_dict().items():
            assert torch.equal(v.cpu(), resumed.loss.state_dict()[k].cpu()), k
        resumed.collector.shutdown()
    gpu.collector.shutdown()
