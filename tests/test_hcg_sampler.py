import math

import torch
from helpers import coded_episodes, l2_reward
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose

from torchrl_hcg.data import (
    ClusterSkewedGMM,
    HCGSampler,
    HERRelabel,
    NeighbourIndex,
    RelativeGoal,
    ReplayNeighbourIndex,
)
from torchrl_hcg.modules import GoalNormalizer

T = 20


def _two_region_episodes(n):
    """Achieved goals stay near (0, 0) for 18 steps and jump to (1, 1) for the last 2."""
    eps = coded_episodes(range(n), T)
    ag = torch.zeros(n, T, 2)
    ag[:, -2:] = 1.0
    eps["next", "achieved_goal"] = ag + 0.01 * torch.randn(n, T, 2)
    eps["achieved_goal"] = torch.cat([torch.zeros(n, 1, 2), eps["next", "achieved_goal"][:, :-1]], 1)
    # a constant state: the clusters of (s, g) then differ by goal only
    eps["observation"] = torch.zeros(n, T, 2)
    eps["next", "observation"] = torch.zeros(n, T, 2)
    goal = 0.01 * torch.randn(n, 1, 2).expand(n, T, 2)  # original goals near the common region
    eps["desired_goal"] = goal.clone()
    eps["next", "desired_goal"] = goal.clone()
    return eps


def _stock_buffer(alpha=-1.0, seed=0, use_curriculum=True):
    norm = GoalNormalizer(2, 2)
    # all indexed points under hindsight goals: the valid experiences then have the
    # cluster distribution of HER's draws (p_ve ~ p_he), the skew-fit setting
    index = ReplayNeighbourIndex(norm, NeighbourIndex(num_clusters=2, radius=10.0, seed=0), hindsight_fraction=1.0,
                                 generator=torch.Generator().manual_seed(0), goal_space="absolute")
    sampler = HCGSampler(index, replay_k=4, num_candidates=8, curriculum=ClusterSkewedGMM(alpha=alpha),
                         use_curriculum=use_curriculum)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(50 * T, ndim=2),
        sampler=sampler,
        transform=Compose(HERRelabel(l2_reward(0.05), sampler=sampler), RelativeGoal()),
        batch_size=512,
        dim_extend=0,
        generator=torch.Generator().manual_seed(seed),
    )
    torch.manual_seed(0)
    rb.extend(_two_region_episodes(20))
    index.rebuild(rb)
    return rb, sampler, index


def _fit(sampler, index):
    p = index.index.payload
    return sampler.update_curriculum(p["goal_feature"], index.index.cluster_of_points)


def test_composes_into_stock_buffer_and_relabels_consistently():
    rb, sampler, index = _stock_buffer()
    b = rb.sample()
    assert {"her_goal", "her_mask", "relative_goal"} <= set(b.keys())
    assert torch.equal(b["relative_goal"], b["desired_goal"] - b["achieved_goal"])
    _fit(sampler, index)
    b = rb.sample()
    m = b["her_mask"]
    assert torch.equal(b["desired_goal"][m], b["her_goal"][m])
    assert torch.equal(b["next", "reward"], l2_reward(0.05)(b["next", "achieved_goal"], b["desired_goal"]))


def test_curriculum_goals_stay_in_the_future_of_the_same_episode():
    rb, sampler, index = _stock_buffer()
    _fit(sampler, index)
    storage = rb.storage
    (ep, t), info = sampler.sample(storage, 2048)
    goals, mask = info["her_goal"], info["her_mask"]
    future = storage._storage["next", "achieved_goal"][ep]  # [B, T, 2] of the same episode
    hit = (future == goals[:, None]).all(-1)  # where in the episode the goal comes from
    tprime = hit.float().argmax(-1)
    assert bool(hit.any(-1)[mask].all())
    assert bool((tprime[mask] >= t[mask]).all())


def test_skew_moves_sampled_goals_toward_the_rare_region():
    def rare_share(rb):
        b = rb.sample()
        g = b["her_goal"][b["her_mask"]]
        return (g[:, 0] > 0.5).float().mean().item()

    def he_entropy(sampler):
        p = sampler._he_counts.double() / sampler._he_counts.sum()
        return -(p * p.clamp_min(1e-12).log()).sum().item()

    rb_her, _, _ = _stock_buffer(use_curriculum=False)
    rb_hcg, sampler, index = _stock_buffer(alpha=-1.0)
    rb_hcg.sample(4096)  # p_he counted from the draws before the first update (plain HER)
    h_before = he_entropy(sampler)
    stats = _fit(sampler, index)
    her = sum(rare_share(rb_her) for _ in range(4)) / 4
    hcg = sum(rare_share(rb_hcg) for _ in range(4)) / 4
    # the clusters of the hindsight experiences drawn after the update are more even
    assert he_entropy(sampler) > h_before + 0.02
    # uniform future goals hit the 2 last steps rarely; the skewed GMM up-weights that cluster
    assert her < 0.4  # expected share: mean over t of 2/(T - t) (capped at 1), about 0.31
    assert hcg > her + 0.05
    assert stats["hcg/entropy_p_skewed"] > stats["hcg/entropy_p_ve"]
    assert stats["hcg/entropy_p_skewed"] <= math.log(2) + 1e-6


def test_alpha_zero_keeps_p_ve():
    rb, sampler, index = _stock_buffer(alpha=0.0)
    rb.sample(2048)
    _fit(sampler, index)
    assert torch.allclose(sampler.curriculum.cluster_weights, sampler.curriculum.p_ve)


def test_seeded_and_checkpointed_sampler_is_deterministic(tmp_path):
    rb1, s1, i1 = _stock_buffer(seed=5)
    rb2, s2, i2 = _stock_buffer(seed=5)
    rb1.sample()
    rb2.sample()
    _fit(s1, i1)
    _fit(s2, i2)
    b1, b2 = rb1.sample(), rb2.sample()
    assert torch.equal(b1["index"], b2["index"]) and torch.equal(b1["her_goal"], b2["her_goal"])
    # checkpoint round trip: a fresh sampler loads the curriculum and continues identically
    s1.dumps(tmp_path)
    rb3, s3, _ = _stock_buffer(seed=5)
    s3.loads(tmp_path)
    rb3._rng.set_state(rb1._rng.get_state())
    probe = torch.randn(16, 2)
    assert torch.equal(s3.curriculum.log_prob(probe), s1.curriculum.log_prob(probe))
    assert torch.equal(rb3.sample()["her_goal"], rb1.sample()["her_goal"])
    assert s3.diagnostics() == s1.diagnostics()


def test_fast_component_densities_match_torch_distributions():
    rb, sampler, index = _stock_buffer(alpha=-0.5)
    rb.sample(1024)
    _fit(sampler, index)
    x = torch.randn(50, 2) * 0.5 + 0.5
    sampler.weighting = "density"
    torch.testing.assert_close(sampler.log_weights(x), sampler.curriculum.log_prob(x), atol=1e-4, rtol=1e-4)
    comp = sampler.curriculum.distribution.component_distribution.log_prob(x.unsqueeze(-2))
    torch.testing.assert_close(sampler._component_log_probs(x), comp, atol=1e-4, rtol=1e-4)
