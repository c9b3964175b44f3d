"""Tests of the cluster-skewed GMM curriculum (Section 3.3, Eq. 8)."""
import math

import pytest
import torch
from torch.distributions import MultivariateNormal

from torchrl_hcg.data.curriculum import ClusterSkewedGMM

MEANS = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])


def _entropy(p):
    p = p[p > 0]
    return float(-(p * p.log()).sum())


def _imbalanced(sizes=(1000, 100, 10), seed=0):
    g = torch.Generator().manual_seed(seed)
    goals, clusters = [], []
    for k, size in enumerate(sizes):
        goals.append(MEANS[k] + 0.5 * torch.randn(size, 2, generator=g))
        clusters.append(torch.full((size,), k, dtype=torch.long))
    return torch.cat(goals), torch.cat(clusters)


def _nearest_blob(x):
    return torch.cdist(x, MEANS).argmin(-1)


class TestSkew:
    @pytest.mark.parametrize("alpha", [-0.5, -1.0])
    def test_skew_increases_entropy_and_balances_samples(self, alpha):
        goals, clusters = _imbalanced()
        gmm = ClusterSkewedGMM(alpha=alpha)
        # hindsight experiences sampled proportionally to the data: p_he == p_ve
        gmm.update(goals, clusters, sampled_clusters=clusters, num_clusters=3)
        h_ve, h_sk = _entropy(gmm.p_ve), _entropy(gmm.cluster_weights)
        assert h_sk > h_ve + 0.1
        # the clusters of goals drawn from the GMM move toward uniform
        samples = gmm.sample(20_000, generator=torch.Generator().manual_seed(1))
        hist = torch.bincount(_nearest_blob(samples), minlength=3).double() / 20_000
        h_samples = _entropy(hist)
        assert h_samples > h_ve + 0.1
        assert abs(h_samples - h_sk) < 0.02
        assert h_samples <= math.log(3) + 1e-6
        # rare clusters gain, the frequent one loses
        assert hist[0] < gmm.p_ve[0] and hist[2] > gmm.p_ve[2]
        d = gmm.diagnostics()
        assert d["entropy_p_skewed"] == pytest.approx(h_sk)
        assert d["entropy_p_ve"] == pytest.approx(h_ve)
        assert d["num_nonempty_clusters"] == 3

    @pytest.mark.parametrize(
        "alpha, expected",
        [
            # p_ve = [0.9, 0.1]; sampled 900/100 with smoothing 1 -> p_he = [901/1002, 101/1002]
            # alpha -1: p_skewed ∝ [0.9 * 1002/901, 0.1 * 1002/101] = [1.00089, 0.99208] -> [0.50222, 0.49778]
            (-1.0, (0.9 * 1002 / 901, 0.1 * 1002 / 101)),
            # alpha -0.5: ∝ [0.9 * (901/1002)^-0.5, 0.1 * (101/1002)^-0.5] = [0.94911, 0.31497] -> [0.75083, 0.24917]
            (-0.5, (0.9 * (901 / 1002) ** -0.5, 0.1 * (101 / 1002) ** -0.5)),
        ],
    )
    def test_eq8_with_exact_histograms(self, alpha, expected):
        goals = torch.randn(10, 1, generator=torch.Generator().manual_seed(0))
        clusters = torch.tensor([0] * 9 + [1])
        sampled = torch.tensor([0] * 900 + [1] * 100)
        gmm = ClusterSkewedGMM(alpha=alpha, he_smoothing=1.0)
        gmm.update(goals, clusters, sampled, num_clusters=2)
        torch.testing.assert_close(gmm.p_ve, torch.tensor([0.9, 0.1]))
        torch.testing.assert_close(gmm.p_he, torch.tensor([901 / 1002, 101 / 1002]))
        a, b = expected
        torch.testing.assert_close(gmm.cluster_weights, torch.tensor([a / (a + b), b / (a + b)]))

    def test_alpha_zero_is_p_ve(self):
        goals, clusters = _imbalanced()
        gmm = ClusterSkewedGMM(alpha=0.0)
        gmm.update(goals, clusters, sampled_clusters=torch.tensor([2, 2, 2, 1]), num_clusters=3)
        assert torch.equal(gmm.cluster_weights, gmm.p_ve)
        torch.testing.assert_close(gmm.p_ve, torch.tensor([1000 / 1110, 100 / 1110, 10 / 1110]))

    def test_no_sampled_experience_gives_p_ve(self):
        goals, clusters = _imbalanced()
        gmm = ClusterSkewedGMM(alpha=-1.0)
        gmm.update(goals, clusters, sampled_clusters=torch.zeros(0, dtype=torch.long), num_clusters=3)
        torch.testing.assert_close(gmm.p_he, torch.full((3,), 1 / 3))
        torch.testing.assert_close(gmm.cluster_weights, gmm.p_ve)

    def test_empty_clusters_get_zero_weight_and_singletons_a_fallback(self):
        goals, clusters = _imbalanced(sizes=(500, 300, 1))
        clusters = torch.where(clusters == 2, torch.tensor(3), clusters)  # cluster 2 empty, 3 singleton
        gmm = ClusterSkewedGMM(alpha=-1.0, reg_covar=1e-3)
        gmm.update(goals, clusters, sampled_clusters=torch.tensor([0, 1]), num_clusters=4)
        w = gmm.cluster_weights
        assert w[2] == 0 and (w[[0, 1, 3]] > 0).all()
        torch.testing.assert_close(w.sum(), torch.tensor(1.0))
        # singleton: diagonal covariance = count-weighted pooled variance of clusters 0 and 1 + reg
        cov = gmm.covariance_matrix
        var0 = goals[clusters == 0].var(0, unbiased=False)
        var1 = goals[clusters == 1].var(0, unbiased=False)
        pooled = (500 * var0 + 300 * var1) / 800
        torch.testing.assert_close(cov[3], torch.diag(pooled) + 1e-3 * torch.eye(2), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(gmm.loc[3], goals[clusters == 3][0])
        # the empty component can never be sampled
        comps = gmm.sample_with_clusters(5000, generator=torch.Generator().manual_seed(0))[1]
        assert not (comps == 2).any()
        assert torch.isfinite(gmm.log_prob(goals)).all()


class TestFit:
    def test_recovers_means_and_covariances(self):
        g = torch.Generator().manual_seed(0)
        true_means = torch.tensor([[0.0, 0.0, 0.0], [4.0, -2.0, 1.0], [-3.0, 3.0, 2.0]])
        a = torch.tensor([[[1.0, 0.0, 0.0], [0.5, 0.6, 0.0], [0.2, -0.3, 0.4]],
                          [[0.3, 0.0, 0.0], [0.1, 0.5, 0.0], [0.0, 0.2, 0.8]],
                          [[0.7, 0.0, 0.0], [-0.4, 0.3, 0.0], [0.1, 0.1, 0.2]]])
        true_covs = a @ a.transpose(-1, -2)
        goals, clusters = [], []
        for k in range(3):
            eps = torch.randn(8000, 3, generator=g)
            goals.append(true_means[k] + eps @ a[k].T)
            clusters.append(torch.full((8000,), k))
        perm = torch.randperm(24_000, generator=g)
        goals, clusters = torch.cat(goals)[perm], torch.cat(clusters)[perm]
        gmm = ClusterSkewedGMM(alpha=-0.5, reg_covar=1e-6)
        gmm.update(goals, clusters, clusters, num_clusters=3)
        torch.testing.assert_close(gmm.loc, true_means, atol=0.05, rtol=0)
        torch.testing.assert_close(gmm.covariance_matrix, true_covs, atol=0.05, rtol=0.05)
        # equal cluster sizes: the skew changes nothing
        torch.testing.assert_close(gmm.cluster_weights, torch.full((3,), 1 / 3))
        # mixture covariance trace against the empirical one of samples
        samples = gmm.sample(50_000, generator=torch.Generator().manual_seed(3))
        emp = torch.cov(samples.T).trace().item()
        assert gmm.diagnostics()["mixture_cov_trace"] == pytest.approx(emp, rel=0.03)
        assert gmm.diagnostics()["gmm_spread"] == pytest.approx(
            true_covs.diagonal(dim1=-2, dim2=-1).sum(-1).mean().item(), rel=0.05
        )

    def test_log_prob_one_component_by_hand(self):
        g = torch.Generator().manual_seed(4)
        goals = torch.randn(200, 3, generator=g) * torch.tensor([1.0, 2.0, 0.5]) + 1.0
        reg = 1e-3
        gmm = ClusterSkewedGMM(alpha=-1.0, reg_covar=reg, dtype=torch.float64)
        gmm.update(goals, torch.zeros(200, dtype=torch.long), torch.zeros(7, dtype=torch.long), num_clusters=1)
        x = goals.double()
        mean = x.mean(0)
        cov = (x - mean).T @ (x - mean) / 200 + reg * torch.eye(3, dtype=torch.float64)  # MLE + reg
        queries = torch.randn(10, 3, generator=g).double()
        expected = MultivariateNormal(mean, covariance_matrix=cov).log_prob(queries)
        torch.testing.assert_close(gmm.log_prob(queries), expected)
        assert gmm.cluster_weights.tolist() == [1.0]
        torch.testing.assert_close(gmm.component_log_probs(queries)[:, 0], expected)

    def test_component_log_probs_by_hand(self):
        # N(x | mu, diag(s^2)): -0.5 * sum((x - mu)^2 / s^2) - sum(log s) - 0.5 * G * log(2 pi)
        r = math.sqrt(2.0)
        cross = torch.tensor([[r, 0.0], [-r, 0.0], [0.0, r], [0.0, -r]])  # mean 0, variances (1, 1)
        goals = torch.cat([torch.tensor([1.0, 12.0]) + cross * torch.tensor([1.0, 2.0]),
                           torch.tensor([22.0, 1.0]) + cross * torch.tensor([2.0, 1.0])])
        gmm = ClusterSkewedGMM(alpha=0.0, reg_covar=0.0)
        gmm.update(goals, torch.tensor([0] * 4 + [1] * 4), torch.tensor([0]), num_clusters=2)
        # cluster 0: mu (1, 12), var (1, 4); cluster 1: mu (22, 1), var (4, 1) (+ the 1e-10 floor)
        x = torch.tensor([[1.0, 12.0], [2.0, 10.0]])
        c = -math.log(2 * math.pi)
        expected = torch.tensor([
            [c - math.log(2.0), c - 0.5 * (21**2 / 4 + 11**2) - math.log(2.0)],
            [c - 0.5 * (1 + 1) - math.log(2.0), c - 0.5 * (20**2 / 4 + 9**2) - math.log(2.0)],
        ], dtype=torch.float64)
        for impl in ("quadratic", "cholesky32"):
            torch.testing.assert_close(gmm.component_log_probs(x, impl=impl).double(), expected, atol=1e-5, rtol=1e-6)
        with pytest.raises(ValueError, match="impl"):
            gmm.component_log_probs(x, impl="other")
        with pytest.raises(ValueError, match="G=2"):
            gmm.component_log_probs(torch.zeros(3, 3))

    def test_component_log_probs_follow_a_reload(self):
        goals, clusters = _imbalanced()
        gmm, other = ClusterSkewedGMM(alpha=-0.5), ClusterSkewedGMM(alpha=-0.5)
        gmm.update(goals, clusters, clusters[:300], num_clusters=3)
        other.update(goals + 1.0, clusters, clusters[:300], num_clusters=3)
        q = torch.randn(20, 2)
        before = other.component_log_probs(q)  # factors cached for other's first fit
        other.load_state_dict(gmm.state_dict())
        assert not torch.equal(other.component_log_probs(q), before)
        assert torch.equal(other.component_log_probs(q), gmm.component_log_probs(q))


class TestSamplingAndState:
    def _fitted(self):
        goals, clusters = _imbalanced()
        gmm = ClusterSkewedGMM(alpha=-0.5)
        gmm.update(goals, clusters, clusters[:300], num_clusters=3)
        return gmm

    def test_sample_determinism(self):
        gmm = self._fitted()
        a = gmm.sample(100, generator=torch.Generator().manual_seed(42))
        b = gmm.sample(100, generator=torch.Generator().manual_seed(42))
        c = gmm.sample(100, generator=torch.Generator().manual_seed(43))
        assert a.shape == (100, 2) and torch.equal(a, b) and not torch.equal(a, c)
        x, comp = gmm.sample_with_clusters(100, generator=torch.Generator().manual_seed(42))
        assert torch.equal(x, a) and comp.shape == (100,)
        assert gmm.sample(0).shape == (0, 2)

    def test_state_dict_round_trip(self):
        gmm = self._fitted()
        sd = gmm.state_dict()
        assert all(isinstance(v, torch.Tensor) for v in sd.values())
        other = ClusterSkewedGMM(alpha=-0.5)
        other.load_state_dict(sd)
        assert other.is_fitted and other.num_updates == 1
        for key in ("p_ve", "p_he", "cluster_weights", "loc", "covariance_matrix"):
            assert torch.equal(sd[key], other.state_dict()[key]), key
        q = torch.randn(20, 2)
        torch.testing.assert_close(other.log_prob(q), gmm.log_prob(q))
        g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
        assert torch.equal(other.sample(50, generator=g1), gmm.sample(50, generator=g2))
        assert other.diagnostics() == gmm.diagnostics()
        # unfitted round trip
        fresh = ClusterSkewedGMM()
        fresh.load_state_dict(ClusterSkewedGMM().state_dict())
        assert not fresh.is_fitted
        with pytest.raises(KeyError, match="lacks"):
            fresh.load_state_dict({"num_updates": torch.tensor(1), "p_ve": sd["p_ve"]})

    def test_unfitted(self):
        gmm = ClusterSkewedGMM()
        assert not gmm.is_fitted and gmm.diagnostics() == {}
        with pytest.raises(RuntimeError, match="before the first update"):
            gmm.log_prob(torch.zeros(3, 2))
        with pytest.raises(RuntimeError, match="before the first update"):
            gmm.sample(3)

    def test_validation(self):
        with pytest.raises(ValueError, match="alpha"):
            ClusterSkewedGMM(alpha=0.5)
        with pytest.raises(ValueError, match="alpha"):
            ClusterSkewedGMM(alpha=-1.5)
        with pytest.raises(ValueError, match="he_smoothing"):
            ClusterSkewedGMM(he_smoothing=0.0)
        gmm = ClusterSkewedGMM()
        goals = torch.randn(4, 2)
        with pytest.raises(ValueError, match=r"clusters must lie in \[0, num_clusters=2\)"):
            gmm.update(goals, torch.tensor([0, 1, 2, 0]), torch.tensor([0]), num_clusters=2)
        with pytest.raises(ValueError, match="sampled_clusters"):
            gmm.update(goals, torch.tensor([0, 1, 1, 0]), torch.tensor([-1]), num_clusters=2)
        with pytest.raises(ValueError, match="one entry per relative goal"):
            gmm.update(goals, torch.tensor([0, 1]), torch.tensor([0]), num_clusters=2)
        with pytest.raises(ValueError, match="M = 0"):
            gmm.update(torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), torch.tensor([0]), num_clusters=2)
        gmm.update(goals, torch.tensor([0, 1, 1, 0]), torch.tensor([0]), num_clusters=2)
        with pytest.raises(ValueError, match="G=2"):
            gmm.log_prob(torch.zeros(3, 3))
