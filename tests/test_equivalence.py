"""Degenerate equivalence through the whole builder (issue 23): EBP, CHER and HCG with their
own ingredient switched off must train exactly as HER does.

Each setting is built from a config by ``build_trainer`` (envs, networks, sampler, buffer,
transform, loss, hooks, normaliser updates, per-kind config), trained with the same seed
on FetchPush-v4 with baselines' settings, and compared with HER: every batch the loss sees
(a digest of its bytes), every loss value, the training metrics and the final parameters,
bit for bit. The draws can be aligned, so no statistical test is needed:

* EBP with one energy for every episode (``ebp.energy=constant``) draws rows uniformly with
  HER's own draws (and so does EBP when every energy is zero);
* CHER keeping every candidate (``cher.num_candidates = cher.num_selected``, plain greedy)
  returns the candidates, which are HER's draws, in draw order;
* HCG with ``hcg.curriculum=false`` and ``hcg.lower_bound=false`` uses HER's sampler and the
  usual target while still building its index and computing (but not using) the bound, at
  every step or (``hcg.diagnose_every``) at every 7th.

The fast test runs 3 cycles; the slow one a whole baselines epoch (50 cycles, 2,000
updates).
"""
from __future__ import annotations

import copy
import hashlib

import pytest
import torch

from torchrl_hcg.trainers import build_trainer

SETTINGS = {
    "ebp_constant": {"replay.kind": "ebp", "ebp.energy": "constant"},
    "ebp_zero": {"replay.kind": "ebp"},  # energies patched to zero below
    "cher_keep_all": {"replay.kind": "cher", "cher.num_candidates": 64, "cher.num_selected": 64,
                      "cher.stochastic": False},
    "hcg_off": {"replay.kind": "hcg", "hcg.curriculum": False, "hcg.lower_bound": False},
    # the same with Eq. 6's terms computed on every 7th step only (hcg.diagnose_every)
    "hcg_off_sparse": {"replay.kind": "hcg", "hcg.curriculum": False, "hcg.lower_bound": False,
                       "hcg.diagnose_every": 7},
}
#: metrics only one method logs (its diagnostics), and clocks
_OWN = ("hcg/", "cher/", "train/hcg/", "train/cher/", "time/", "wall_time")


def _cfg(cycles: int, **over) -> dict:
    cfg = {
        "seed": 3,
        "env": {"name": "FetchPush-v4"},
        "replay": {"kind": "her", "size": 200_000},
        "trainer": {"epochs": 1, "cycles_per_epoch": cycles, "episodes_per_cycle": 2, "updates_per_cycle": 40,
                    "batch_size": 256, "test_episodes": 2},
    }
    cfg = copy.deepcopy(cfg)
    for dotted, value in over.items():
        node = cfg
        *path, last = dotted.split(".")
        for p in path:
            node = node.setdefault(p, {})
        node[last] = value
    return cfg


def _digest(td) -> str:
    h = hashlib.sha1()
    for key in sorted(td.keys(True, True), key=str):
        h.update(str(key).encode())
        h.update(td.get(key).contiguous().numpy().tobytes())
    return h.hexdigest()


#: the batch entries every loss reads: what HER's relabelling produces
_BATCH_KEYS = ["observation", "achieved_goal", "desired_goal", "action",
               ("next", "observation"), ("next", "achieved_goal"), ("next", "desired_goal"), ("next", "reward"),
               "her_mask"]


def _train(cfg: dict, zero_energy: bool = False) -> dict:
    trainer = build_trainer(cfg)
    try:
        if zero_energy:
            trainer.replay_buffer.sampler.energy_fn = lambda traj: torch.zeros(traj.shape[0])
        digests, losses = [], []
        forward = trainer.loss.forward

        def recording_forward(td):
            digests.append(_digest(td.select(*_BATCH_KEYS)))
            out = forward(td)
            losses.append((out["loss_value"].item(), out["loss_actor"].item()))
            return out

        trainer.loss.forward = recording_forward
        history = trainer.train()
        params = torch.cat([p.detach().reshape(-1) for p in trainer.loss.parameters()])
        return {"digests": digests, "losses": losses, "history": history, "params": params,
                "sampler": trainer.replay_buffer.sampler}
    finally:
        trainer.collector.shutdown()


def _shared_metrics(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in h.items() if not k.startswith(_OWN)} for h in history]


def _check_equal(her: dict, other: dict, name: str) -> None:
    assert len(other["digests"]) == len(her["digests"]) > 0
    first = next((i for i, (a, b) in enumerate(zip(her["digests"], other["digests"])) if a != b), None)
    assert first is None, f"{name}: batch {first} differs from HER's"
    assert other["losses"] == her["losses"], f"{name}: losses differ"
    assert _shared_metrics(other["history"]) == _shared_metrics(her["history"]), f"{name}: metrics differ"
    assert torch.equal(other["params"], her["params"]), f"{name}: parameters differ"


def _run_all(cycles: int) -> None:
    her = _train(_cfg(cycles))
    assert 0.75 < her["history"][-1]["train/relabel_fraction"] < 0.85  # relabelling does happen
    for name, over in SETTINGS.items():
        other = _train(_cfg(cycles, **over), zero_energy=name == "ebp_zero")
        _check_equal(her, other, name)
        if name.startswith("hcg_off"):  # HCG's index was built and its bound computed, just not used
            assert other["history"][-1]["train/hcg/replaced_fraction"] == 0.0
            assert 0.0 <= other["history"][-1]["train/hcg/neighbour_fraction"] <= 1.0  # computed, not NaN
        if name == "ebp_constant":
            assert bool((other["sampler"].energies > 0).all())


def test_degenerate_settings_equal_her_for_three_cycles():
    _run_all(cycles=3)


@pytest.mark.slow
def test_degenerate_settings_equal_her_for_one_epoch():
    _run_all(cycles=50)


def test_a_real_ingredient_does_change_the_batches():
    """The comparison can fail: EBP's energy, CHER's selection and HCG's bound each change
    the batches or the losses within 3 cycles."""
    her = _train(_cfg(3))
    for over in (
        {"replay.kind": "ebp"},
        {"replay.kind": "cher"},
        # the bound where every state counts as unfamiliar; the curriculum updated every cycle
        {"replay.kind": "hcg", "hcg.curriculum": False, "hcg.eps2": 1e9},
        {"replay.kind": "hcg", "hcg.lower_bound": False, "hcg.curriculum_every": 1},
    ):
        other = _train(_cfg(3, **over))
        assert other["digests"] != her["digests"] or other["losses"] != her["losses"], over


#: the relabelling and networks of preset=mrl / preset=fast (mrl's "futureactual": half of the
#: relabelled rows take a stored desired goal once the buffer holds actual_warm_up steps, here
#: reached in the second cycle; LayerNorm; a target update every 10 steps)
_PRESET = {"replay.actual_fraction": 0.5, "replay.actual_warm_up": 150, "model.layer_norm": True,
           "optim.target_update_every": 10}


def test_degenerate_hcg_equals_her_under_the_preset_relabelling():
    """The HCG arms run under preset=fast share HER's futureactual path: with curriculum and
    bound off (the bound's terms computed, at every step or every 7th) HCG trains to HER's bits
    there too, and the actual goals do enter the batches."""
    her = _train(_cfg(3, **_PRESET))
    assert her["sampler"].actual_fraction == 0.5
    for name in ("hcg_off", "hcg_off_sparse"):
        other = _train(_cfg(3, **_PRESET, **SETTINGS[name]))
        _check_equal(her, other, f"{name} under the preset")
    plain = _train(_cfg(3, **{**_PRESET, "replay.actual_fraction": 0.0}))
    # the actual goals change HER's batches (so the equality above covers them)
    assert plain["digests"][40:] != her["digests"][40:]
