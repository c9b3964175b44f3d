"""Layering: data/ depends on nothing above it; keys are configurable; transforms declare keys."""
import ast
from pathlib import Path

import torch
from helpers import coded_episodes, l2_reward
from tensordict import TensorDict
from torchrl.envs import Compose

import torchrl_hcg
from torchrl_hcg.data import (
    HCGSampler,
    HCGUpdater,
    HERRelabel,
    NeighbourIndex,
    RelativeGoal,
    ReplayNeighbourIndex,
    make_episode_buffer,
)
from torchrl_hcg.modules import GoalNormalizer

PKG = Path(torchrl_hcg.__file__).parent
ABOVE_DATA = ("torchrl_hcg.objectives", "torchrl_hcg.modules", "torchrl_hcg.trainers", "torchrl_hcg.envs",
              "torchrl_hcg.utils")


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_data_imports_nothing_above_it():
    offenders = {
        f.name: sorted(m for m in _imports(f) if m.startswith(ABOVE_DATA))
        for f in sorted((PKG / "data").glob("*.py"))
    }
    assert not {k: v for k, v in offenders.items() if v}, offenders
    assert {m for m in _imports(PKG / "functional.py") if m.startswith("torchrl_hcg")} == set()


def test_eq3_distance_is_shared_and_reexported():
    from torchrl_hcg.functional import augmented_distance
    from torchrl_hcg.objectives import augmented_distance as a2
    from torchrl_hcg.objectives.bounds import augmented_distance as a1

    assert a1 is augmented_distance and a2 is augmented_distance


def test_her_relabel_declares_its_keys():
    t = HERRelabel(l2_reward(), desired_goal_key="goal", achieved_goal_key=("next", "ag"),
                   reward_key=("next", "r"), mask_key="m")
    assert t.in_keys == ["goal", ("next", "ag")]
    assert t.out_keys == ["goal", ("next", "goal"), ("next", "r"), "m"]
    assert RelativeGoal().out_keys == ["relative_goal"]


def _renamed(eps: TensorDict) -> TensorDict:
    """The same episodes under other keys: s -> obs, g -> goal, g_s -> ag, a -> act."""
    out = TensorDict({"obs": eps["observation"], "goal": eps["desired_goal"], "ag": eps["achieved_goal"],
                      "act": eps["action"], "next": {"ag": eps["next", "achieved_goal"],
                      "obs": eps["next", "observation"], "goal": eps["next", "desired_goal"],
                      "r": eps["next", "reward"],
                      "done": eps["next", "done"]}}, eps.shape)
    return out


def test_every_hcg_key_is_configurable():
    T = 10
    torch.manual_seed(0)
    eps = coded_episodes(range(8), T)
    eps["achieved_goal"] += 0.1 * torch.randn(8, T, 2)
    keys = dict(observation_key="obs", desired_goal_key="goal", state_goal_key="ag", action_key="act",
                achieved_goal_key=("next", "ag"))
    index = ReplayNeighbourIndex(GoalNormalizer(2, 2), NeighbourIndex(num_clusters=4, radius=10.0, seed=0), **keys)
    sampler = HCGSampler(index, num_candidates=4, achieved_goal_key=("next", "ag"), goal_key="hg", mask_key="hm")
    assert (sampler.observation_key, sampler.state_goal_key, sampler.desired_goal_key) == ("obs", "ag", "goal")
    relabel = HERRelabel(l2_reward(), sampler=sampler, desired_goal_key="goal", achieved_goal_key=("next", "ag"),
                         reward_key=("next", "r"))
    rb = make_episode_buffer(200, T, sampler=sampler, batch_size=32, generator=torch.Generator().manual_seed(0),
                             transform=Compose(relabel, RelativeGoal(desired_goal_key="goal", achieved_goal_key="ag")))
    rb.extend(_renamed(eps))
    hcg = HCGUpdater(rb, rebuild_every=4, curriculum_every=1, min_valid=1)
    hcg.after_extend(8)
    assert set(index.index.payload.keys()) == {"obs", "goal", "ag", "act", "goal_feature"}
    rb.sample()
    hcg.after_update()
    assert sampler.curriculum.is_fitted
    batch = rb.sample()  # the SIR path, with the renamed keys
    assert batch["hm"].any()
    ag_next = rb.storage[:]["next", "ag"]
    row_goals = ag_next[batch["obs"][:, 0].long()]  # [B, T, G]: each row's own episode (obs[0] is its id)
    relabelled = batch["hm"]
    assert ((row_goals[relabelled] == batch["goal"][relabelled].unsqueeze(1)).all(-1)).any(-1).all()
    assert index.query(batch["next"], gather=False)["mask"].shape[0] == 32


def test_relative_goal_feeds_the_index_queries():
    T = 10
    eps = coded_episodes(range(6), T)
    rb = make_episode_buffer(200, T)
    rb.extend(eps)
    index = ReplayNeighbourIndex(GoalNormalizer(2, 2), NeighbourIndex(num_clusters=2, radius=10.0, seed=0))
    index.rebuild(rb)
    td = RelativeGoal()(eps[0].clone())
    d_written = index.query(td, gather=False)["distance"]
    d_recomputed = index.query(td.exclude("relative_goal"), gather=False)["distance"]
    assert torch.equal(d_written, d_recomputed)  # RelativeGoal's output is what the query reads
    td["relative_goal"] = td["relative_goal"] + 100.0
    assert not torch.equal(index.query(td, gather=False)["distance"], d_written)
