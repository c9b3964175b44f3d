"""Cluster-skewed Gaussian mixture curriculum over relative goals (Section 3.3, Eq. 8).

At iteration ``i`` HCG has ``M`` valid experiences partitioned into ``K`` clusters
and ``N`` hindsight experiences sampled with the current goal distribution ``p_i``.
With the empirical cluster distributions

- ``p_ve(C_k) = (1/M) sum 1{x in C_k}`` over valid experiences,
- ``p_he(C_k) = (1/N) sum 1{x in C_k}`` over sampled hindsight experiences,

the curriculum skews ``p_skewed(C_k) ∝ p_ve(C_k) * p_he(C_k)^alpha`` with
``alpha in [-1, 0]`` (clusters that were replayed often lose weight), fits a
Gaussian ``N(mu_k, Sigma_k)`` to the relative goals of each cluster and sets

``p_{i+1}(g~) = sum_k p_skewed(C_k) N(g~ | mu_k, Sigma_k)``.

Example:
    >>> import torch
    >>> from torchrl_hcg.data.curriculum import ClusterSkewedGMM
    >>> g = torch.Generator().manual_seed(0)
    >>> goals = torch.cat([torch.randn(90, 2, generator=g), torch.randn(10, 2, generator=g) + 5])
    >>> clusters = torch.cat([torch.zeros(90, dtype=torch.long), torch.ones(10, dtype=torch.long)])
    >>> gmm = ClusterSkewedGMM(alpha=-1.0)
    >>> gmm.update(goals, clusters, sampled_clusters=clusters, num_clusters=2)
    >>> gmm.p_ve
    tensor([0.9000, 0.1000])
    >>> gmm.cluster_weights  # p_he ~ p_ve and alpha = -1: close to uniform
    tensor([0.5211, 0.4789])
    >>> gmm.sample(4, generator=torch.Generator().manual_seed(0)).shape
    torch.Size([4, 2])
"""
from __future__ import annotations

import logging
import math

import torch
from torch import Tensor
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

__all__ = ["COMPONENT_LOG_PROB_IMPLS", "ClusterSkewedGMM"]

#: how :meth:`ClusterSkewedGMM.component_log_probs` computes ``log N_k(x)``: ``"quadratic"`` (one
#: float64 matrix product of the quadratic-form features of ``x``) or ``"cholesky32"`` (float32
#: triangular solves, the computation of the HCG sampler before 17 Dec 2026, bit for bit)
COMPONENT_LOG_PROB_IMPLS = ("quadratic", "cholesky32")

logger = logging.getLogger(__name__)


def _entropy(p: Tensor) -> float:
    p = p[p > 0]
    return float(-(p * p.log()).sum())


class ClusterSkewedGMM:
    """Curriculum ``p_{i+1}`` of Eq. 8: a Gaussian mixture over relative goals.

    Args:
        alpha: skew exponent in ``[-1, 0]``. ``0`` reproduces ``p_ve`` exactly;
            ``-1`` with ``p_he == p_ve`` gives a uniform weight over the non-empty
            clusters. Default ``-0.5`` (the paper gives no value; the middle of the
            range halves the log-imbalance per update without the variance of the
            ``-1`` extreme, as in Skew-Fit).
        he_smoothing: additive (Laplace) pseudo-count added to every cluster's count
            of sampled hindsight experiences, ``p_he = (c_k + s) / (N + K s)``; must be
            ``> 0`` so that a cluster never sampled does not get ``0^alpha = inf``
            under ``alpha < 0``. With no sampled experience (``N = 0``) ``p_he`` is
            uniform and ``p_skewed == p_ve``. Default ``1.0``.
        reg_covar: added to the diagonal of every covariance for numerical
            stability (relative goals are normalised, so ``1e-4`` is negligible
            against the typical unit spread). Default ``1e-4``.
        dtype: floating dtype of the fitted parameters. Default ``torch.float32``;
            statistics are accumulated in float64.
        device: device of the fitted parameters (and of :meth:`sample` draws).

    Covariances: clusters with at least 2 points get their maximum-likelihood
    covariance (divided by the count). Clusters with fewer than 2 points get the
    diagonal of the pooled within-cluster covariance (count-weighted over clusters
    with >= 2 points), or the diagonal of the global covariance of all relative
    goals when no cluster has 2 points, or the identity when ``M < 2``. Clusters
    with ``p_ve = 0`` get weight 0 (their mean is 0 and their covariance the
    fallback, only to keep the mixture well-defined).

    Before the first :meth:`update`, ``is_fitted`` is ``False`` and
    :meth:`log_prob` / :meth:`sample` raise a ``RuntimeError``: the caller is
    expected to check ``is_fitted`` and fall back to uniform future goals.

    Example:
        >>> import torch
        >>> gmm = ClusterSkewedGMM(alpha=0.0)
        >>> gmm.is_fitted
        False
        >>> goals = torch.tensor([[0.0], [2.0], [10.0], [12.0]])
        >>> gmm.update(goals, torch.tensor([0, 0, 1, 1]), torch.tensor([0]), num_clusters=2)
        >>> gmm.p_ve, gmm.loc.squeeze(-1)
        (tensor([0.5000, 0.5000]), tensor([ 1., 11.]))
        >>> gmm.log_prob(torch.tensor([[1.0]])).shape
        torch.Size([1])
    """

    def __init__(
        self,
        *,
        alpha: float = -0.5,
        he_smoothing: float = 1.0,
        reg_covar: float = 1e-4,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not (-1.0 <= alpha <= 0.0):
            raise ValueError(f"alpha must be a float in [-1, 0], got {alpha!r}.")
        if not isinstance(he_smoothing, (int, float)) or not (he_smoothing > 0 and math.isfinite(he_smoothing)):
            raise ValueError(f"he_smoothing must be a finite float > 0, got {he_smoothing!r}.")
        if not isinstance(reg_covar, (int, float)) or not (reg_covar >= 0 and math.isfinite(reg_covar)):
            raise ValueError(f"reg_covar must be a finite float >= 0, got {reg_covar!r}.")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}.")
        self.alpha = float(alpha)
        self.he_smoothing = float(he_smoothing)
        self.reg_covar = float(reg_covar)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._p_ve: Tensor | None = None
        self._p_he: Tensor | None = None
        self._weights: Tensor | None = None
        self._loc: Tensor | None = None
        self._cov: Tensor | None = None
        self._counts: Tensor | None = None
        self._scale_tril: Tensor | None = None
        self._dist: MixtureSameFamily | None = None
        self._quad: dict[str, Tensor] | None = None  # component_log_probs' precomputed factors
        self._chol32: dict[str, Tensor] | None = None
        self.num_updates = 0

    # ------------------------------------------------------------------ state
    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`update` (or :meth:`load_state_dict` of a fitted state) ran."""
        return self._dist is not None

    def _require_fitted(self, what: str) -> None:
        if not self.is_fitted:
            raise RuntimeError(
                f"ClusterSkewedGMM.{what}() called before the first update(); check "
                f"`is_fitted` and fall back to uniform future goals until then."
            )

    @property
    def cluster_weights(self) -> Tensor:
        """``p_skewed`` ``[K]``, the mixture weights (empty before the first update)."""
        return self._weights if self._weights is not None else torch.empty(0)

    @property
    def p_ve(self) -> Tensor:
        """``[K]`` cluster histogram of the valid experiences of the last update."""
        return self._p_ve if self._p_ve is not None else torch.empty(0)

    @property
    def p_he(self) -> Tensor:
        """``[K]`` smoothed cluster histogram of the sampled hindsight experiences."""
        return self._p_he if self._p_he is not None else torch.empty(0)

    @property
    def loc(self) -> Tensor:
        """``[K, G]`` component means ``mu_k``."""
        self._require_fitted("loc")
        return self._loc

    @property
    def covariance_matrix(self) -> Tensor:
        """``[K, G, G]`` component covariances ``Sigma_k`` (``reg_covar`` included)."""
        self._require_fitted("covariance_matrix")
        return self._cov

    @property
    def cluster_counts(self) -> Tensor:
        """``[K]`` number of valid experiences per cluster at the last update."""
        self._require_fitted("cluster_counts")
        return self._counts

    @property
    def distribution(self) -> MixtureSameFamily:
        """The fitted ``MixtureSameFamily(Categorical(p_skewed), MultivariateNormal(mu, Sigma))``."""
        self._require_fitted("distribution")
        return self._dist

    # ------------------------------------------------------------------ update
    def update(
        self,
        rel_goals: Tensor,
        clusters: Tensor,
        sampled_clusters: Tensor,
        num_clusters: int,
    ) -> None:
        """Skew the cluster distribution and refit the mixture (Eq. 8).

        Args:
            rel_goals: ``[M, G]`` relative goals of the valid experiences.
            clusters: ``LongTensor[M]`` cluster of each valid experience, in
                ``[0, num_clusters)``.
            sampled_clusters: ``LongTensor[N]`` clusters of the hindsight experiences
                sampled with ``p_i`` since the last update (``N`` may be 0).
            num_clusters: ``K``.
        """
        if not isinstance(num_clusters, int) or isinstance(num_clusters, bool) or num_clusters < 1:
            raise ValueError(f"num_clusters must be an int >= 1, got {num_clusters!r}.")
        if not isinstance(rel_goals, Tensor) or rel_goals.dim() != 2 or not rel_goals.is_floating_point():
            raise ValueError(
                f"rel_goals must be a float tensor [M, G], got "
                f"{tuple(rel_goals.shape) if isinstance(rel_goals, Tensor) else type(rel_goals).__name__}."
            )
        m, gdim = rel_goals.shape
        if m == 0:
            raise ValueError("rel_goals is empty (M = 0): the curriculum needs at least one valid experience.")
        if gdim == 0:
            raise ValueError("rel_goals must have at least one goal dimension, got G = 0.")
        self._check_clusters("clusters", clusters, num_clusters, expected_len=m)
        self._check_clusters("sampled_clusters", sampled_clusters, num_clusters, expected_len=None)

        f64 = torch.float64
        x = rel_goals.detach().to("cpu", f64)
        c = clusters.detach().to("cpu", torch.long)
        sc = sampled_clusters.detach().to("cpu", torch.long)
        k = num_clusters

        # --- cluster histograms
        counts = torch.bincount(c, minlength=k).to(f64)
        p_ve = counts / m
        he_counts = torch.bincount(sc, minlength=k).to(f64)
        p_he = (he_counts + self.he_smoothing) / (he_counts.sum() + k * self.he_smoothing)

        # --- skew: p_skewed ∝ p_ve * p_he^alpha (p_he > 0 thanks to smoothing)
        if self.alpha == 0.0:
            p_skewed = p_ve.clone()
        else:
            nonempty = counts > 0
            logits = torch.full((k,), -math.inf, dtype=f64)
            logits[nonempty] = p_ve[nonempty].log() + self.alpha * p_he[nonempty].log()
            p_skewed = torch.softmax(logits, dim=0)

        # --- per-cluster Gaussians
        sums = torch.zeros(k, gdim, dtype=f64).index_add_(0, c, x)
        loc = sums / counts.clamp_min(1).unsqueeze(-1)
        centred = x - loc[c]
        scatter = torch.zeros(k, gdim, gdim, dtype=f64)
        chunk = max(1, 2**22 // (gdim * gdim))
        for start in range(0, m, chunk):
            xc = centred[start : start + chunk]
            scatter.index_add_(0, c[start : start + chunk], xc.unsqueeze(-1) * xc.unsqueeze(-2))
        cov = scatter / counts.clamp_min(1).view(k, 1, 1)
        enough = counts >= 2
        if enough.any():
            diag = torch.diagonal(cov[enough], dim1=-2, dim2=-1)
            fallback = (diag * counts[enough].unsqueeze(-1)).sum(0) / counts[enough].sum()
        elif m >= 2:
            fallback = x.var(dim=0, unbiased=False)
        else:
            fallback = torch.ones(gdim, dtype=f64)
        cov[~enough] = torch.diag_embed(fallback).expand(int((~enough).sum()), gdim, gdim)
        cov = 0.5 * (cov + cov.transpose(-1, -2)) + self.reg_covar * torch.eye(gdim, dtype=f64)
        if self.reg_covar == 0.0:
            # a degenerate direction would make the Cholesky factor fail: floor it
            cov = cov + 1e-10 * torch.eye(gdim, dtype=f64)

        self._set_params(p_ve, p_he, p_skewed, loc, cov, counts)
        self.num_updates += 1
        logger.debug(
            "ClusterSkewedGMM update %d: K=%d, M=%d, N=%d, H(p_ve)=%.3f, H(p_skewed)=%.3f",
            self.num_updates, k, m, sc.numel(), _entropy(p_ve), _entropy(p_skewed),
        )

    @staticmethod
    def _check_clusters(name: str, t: Tensor, k: int, expected_len: int | None) -> None:
        int_dtypes = (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8)
        if not isinstance(t, Tensor) or t.dim() != 1 or t.dtype not in int_dtypes:
            raise ValueError(
                f"{name} must be a 1-d integer tensor, got "
                f"{(tuple(t.shape), t.dtype) if isinstance(t, Tensor) else type(t).__name__}."
            )
        if expected_len is not None and t.shape[0] != expected_len:
            raise ValueError(f"{name} must have one entry per relative goal ({expected_len}), got {t.shape[0]}.")
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= k):
            raise ValueError(
                f"{name} must lie in [0, num_clusters={k}), got values in [{int(t.min())}, {int(t.max())}]."
            )

    def _set_params(
        self, p_ve: Tensor, p_he: Tensor, p_skewed: Tensor, loc: Tensor, cov: Tensor, counts: Tensor
    ) -> None:
        to = dict(dtype=self.dtype, device=self.device)
        self._p_ve = p_ve.to(**to)
        self._p_he = p_he.to(**to)
        self._weights = p_skewed.to(**to)
        self._loc = loc.to(**to)
        self._cov = cov.to(**to)
        self._counts = counts.to(device=self.device, dtype=torch.long)
        # Cholesky of the stored covariance in float64 (robust, and identical after a reload)
        self._scale_tril = torch.linalg.cholesky(self._cov.to(torch.float64)).to(**to)
        self._dist = MixtureSameFamily(
            Categorical(probs=self._weights),
            MultivariateNormal(self._loc, scale_tril=self._scale_tril),
        )
        self._quad = self._chol32 = None  # component_log_probs' factors, made at its first call

    def _quadratic_factors(self) -> dict[str, Tensor]:
        """Float64 ``W [G(G+1)/2 + G, K]``, ``c [K]`` and ``centre [G]`` such that
        ``log N_k(x) = c_k + phi(x - centre) @ W[:, k]``, ``phi(u) = (u_i u_j for i <= j, u)``:
        ``-(u - m_k)^T P_k (u - m_k) / 2`` expanded, ``P_k = Sigma_k^-1``, ``m_k = mu_k - centre``."""
        if self._quad is None:
            f64 = torch.float64
            cov = self._cov.to(f64)
            gdim = cov.shape[-1]
            chol = torch.linalg.cholesky(cov)
            prec = torch.cholesky_inverse(chol)  # [K, G, G]
            centre = self._loc.to(f64).mean(0)  # shifts the expansion near the data: less cancellation
            m = self._loc.to(f64) - centre
            iu = torch.triu_indices(gdim, gdim, device=cov.device)
            off = 2.0 - torch.eye(gdim, dtype=f64, device=cov.device)  # u_i u_j, i < j, appears twice
            quad = -0.5 * (prec * off)[:, iu[0], iu[1]]  # [K, G(G+1)/2]
            pm = (prec @ m.unsqueeze(-1)).squeeze(-1)  # [K, G]
            log_norm = -torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1) - 0.5 * gdim * math.log(2 * math.pi)
            self._quad = {
                "weight": torch.cat([quad, pm], 1).t().contiguous(),
                "const": log_norm - 0.5 * (m * pm).sum(-1),
                "centre": centre,
                "rows": iu[0],
                "cols": iu[1],
            }
        return self._quad

    def _cholesky32_factors(self) -> dict[str, Tensor]:
        """The float32 factors of the sampler's component densities before 17 Dec 2026."""
        if self._chol32 is None:
            cov = self._cov.double()
            chol = torch.linalg.cholesky(cov)
            self._chol32 = {
                "inv_chol": torch.linalg.inv(chol).float(),  # [K, G, G], L^-1
                "log_norm": (
                    -torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
                    - 0.5 * cov.shape[-1] * math.log(2 * math.pi)
                ).float(),
                "loc": self._loc.float(),
            }
        return self._chol32

    # ------------------------------------------------------------------ density / sampling
    def log_prob(self, rel_goals: Tensor) -> Tensor:
        """Log density of ``p_{i+1}`` at ``rel_goals`` ``[B, G]`` -> ``[B]``.

        Raises:
            RuntimeError: before the first update.
        """
        self._require_fitted("log_prob")
        gdim = self._loc.shape[-1]
        if rel_goals.dim() != 2 or rel_goals.shape[-1] != gdim:
            raise ValueError(f"rel_goals must be [B, G={gdim}], got {tuple(rel_goals.shape)}.")
        return self._dist.log_prob(rel_goals.to(dtype=self.dtype, device=self.device))

    def component_log_probs(self, rel_goals: Tensor, *, impl: str = "quadratic") -> Tensor:
        """``log N(g~ | mu_k, Sigma_k)`` of every component at ``rel_goals`` ``[B, G]`` -> ``[B, K]``.

        ``impl="quadratic"`` (default) expands each Mahalanobis term into a quadratic form
        and evaluates all ``K`` of them with one float64 matrix product of the features
        ``(u_i u_j, u_i)`` of ``u = g~ - centre`` (float64 result; within about 1e-12 relative of
        the exact value for well-conditioned covariances). ``impl="cholesky32"`` is the
        float32 computation the HCG sampler used before 17 Dec 2026 (``L_k^-1 (g~ - mu_k)``
        for every pair, float32 result; bit for bit its values), about 5 times slower and
        with float32 rounding (about 1e-5 relative). The factors are computed once per
        fitted state.

        Example:
            >>> import torch
            >>> gmm = ClusterSkewedGMM(alpha=0.0)
            >>> gmm.update(torch.tensor([[0.0], [2.0], [10.0], [12.0]]), torch.tensor([0, 0, 1, 1]),
            ...            torch.tensor([0]), num_clusters=2)
            >>> x = torch.tensor([[1.0], [11.0]])
            >>> lp = gmm.component_log_probs(x)  # N(1 | 1, 1.0001) and N(1 | 11, 1.0001), ...
            >>> lp.shape, lp.dtype
            (torch.Size([2, 2]), torch.float64)
            >>> ref = gmm.distribution.component_distribution.log_prob(x.unsqueeze(-2))
            >>> bool(torch.allclose(lp.float(), ref, atol=1e-5))
            True
        """
        self._require_fitted("component_log_probs")
        gdim = self._loc.shape[-1]
        if rel_goals.dim() != 2 or rel_goals.shape[-1] != gdim:
            raise ValueError(f"rel_goals must be [B, G={gdim}], got {tuple(rel_goals.shape)}.")
        if impl == "quadratic":
            q = self._quadratic_factors()
            u = rel_goals.to(device=self.device, dtype=torch.float64) - q["centre"]
            features = torch.cat([u[:, q["rows"]] * u[:, q["cols"]], u], 1)
            return torch.addmm(q["const"], features, q["weight"])
        if impl == "cholesky32":
            c = self._cholesky32_factors()
            diff = rel_goals.to(device=self.device, dtype=torch.float32).unsqueeze(-2) - c["loc"]  # [B, K, G]
            z = torch.einsum("kij,nkj->nki", c["inv_chol"], diff)
            return c["log_norm"] - 0.5 * z.square().sum(-1)
        raise ValueError(f"impl must be one of {COMPONENT_LOG_PROB_IMPLS}, got {impl!r}.")

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``n`` relative goals ``[n, G]`` from ``p_{i+1}``.

        Deterministic under ``generator`` (which must live on ``self.device``): the
        component is drawn with ``torch.multinomial`` and the Gaussian noise with
        ``torch.randn``, both with the generator, and mapped through
        ``mu_k + L_k eps`` with ``L_k`` the Cholesky factor of ``Sigma_k``.

        Raises:
            RuntimeError: before the first update.
        """
        return self.sample_with_clusters(n, generator)[0]

    def sample_with_clusters(self, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Like :meth:`sample`, also returning the component ``LongTensor[n]`` of each draw.

        Uses the same random stream as :meth:`sample`: with equal generator states,
        the goals are identical.
        """
        self._require_fitted("sample_with_clusters")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ValueError(f"n must be an int >= 0, got {n!r}.")
        gdim = self._loc.shape[-1]
        if n == 0:
            return self._loc.new_empty(0, gdim), torch.empty(0, dtype=torch.long, device=self.device)
        comp = torch.multinomial(self._weights, n, replacement=True, generator=generator)
        eps = torch.randn(n, gdim, generator=generator, dtype=self.dtype, device=self.device)
        return self._loc[comp] + (self._scale_tril[comp] @ eps.unsqueeze(-1)).squeeze(-1), comp

    # ------------------------------------------------------------------ diagnostics
    def diagnostics(self) -> dict[str, float]:
        """Scalars to log after an update (empty dict before the first one).

        Keys: ``entropy_p_he``, ``entropy_p_ve``, ``entropy_p_skewed`` (nats),
        ``max_entropy`` (``log`` of the number of non-empty clusters),
        ``gmm_spread`` (``sum_k p_skewed_k tr(Sigma_k)``, the mean within-component
        variance), ``mixture_cov_trace`` (trace of the covariance of the whole
        mixture, within plus between components), ``num_nonempty_clusters``,
        ``num_clusters``, ``num_updates``.
        """
        if not self.is_fitted:
            return {}
        w = self._weights.to(torch.float64)
        loc = self._loc.to(torch.float64)
        cov = self._cov.to(torch.float64)
        tr = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1)
        mean = (w.unsqueeze(-1) * loc).sum(0)
        between = (w * ((loc - mean) ** 2).sum(-1)).sum()
        nonempty = int((self._counts > 0).sum())
        return {
            "entropy_p_he": _entropy(self._p_he.to(torch.float64)),
            "entropy_p_ve": _entropy(self._p_ve.to(torch.float64)),
            "entropy_p_skewed": _entropy(w),
            "max_entropy": math.log(nonempty) if nonempty else 0.0,
            "gmm_spread": float((w * tr).sum()),
            "mixture_cov_trace": float((w * tr).sum() + between),
            "num_nonempty_clusters": float(nonempty),
            "num_clusters": float(w.numel()),
            "num_updates": float(self.num_updates),
        }

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """Tensors needed to resume the same curriculum (``num_updates`` only when unfitted)."""
        sd = {"num_updates": torch.tensor(self.num_updates, dtype=torch.long)}
        if self.is_fitted:
            sd.update(
                p_ve=self._p_ve.clone(),
                p_he=self._p_he.clone(),
                cluster_weights=self._weights.clone(),
                loc=self._loc.clone(),
                covariance_matrix=self._cov.clone(),
                cluster_counts=self._counts.clone(),
            )
        return sd

    def load_state_dict(self, state_dict: dict[str, Tensor]) -> None:
        """Restore a state from :meth:`state_dict`."""
        keys = ("p_ve", "p_he", "cluster_weights", "loc", "covariance_matrix", "cluster_counts")
        if "num_updates" not in state_dict:
            raise KeyError("state_dict lacks 'num_updates'; was it produced by ClusterSkewedGMM.state_dict()?")
        present = [k for k in keys if k in state_dict]
        if present and len(present) != len(keys):
            missing = sorted(set(keys) - set(present))
            raise KeyError(f"state_dict of a fitted ClusterSkewedGMM lacks {missing}.")
        self.num_updates = int(state_dict["num_updates"])
        if not present:
            self._p_ve = self._p_he = self._weights = self._loc = self._cov = None
            self._counts = self._scale_tril = self._dist = None
            self._quad = self._chol32 = None
            return
        k = state_dict["cluster_weights"].shape[0]
        loc = state_dict["loc"]
        if (
            loc.dim() != 2
            or loc.shape[0] != k
            or state_dict["covariance_matrix"].shape != (k, loc.shape[1], loc.shape[1])
        ):
            raise ValueError(
                f"inconsistent shapes in state_dict: cluster_weights {tuple(state_dict['cluster_weights'].shape)}, "
                f"loc {tuple(loc.shape)}, covariance_matrix {tuple(state_dict['covariance_matrix'].shape)}."
            )
        self._set_params(
            state_dict["p_ve"],
            state_dict["p_he"],
            state_dict["cluster_weights"],
            loc,
            state_dict["covariance_matrix"],
            state_dict["cluster_counts"],
        )

    def __repr__(self) -> str:
        k = 0 if self._weights is None else self._weights.numel()
        return (
            f"{type(self).__name__}(alpha={self.alpha}, he_smoothing={self.he_smoothing}, "
            f"reg_covar={self.reg_covar}, fitted={self.is_fitted}, num_clusters={k}, "
            f"num_updates={self.num_updates})"
        )
