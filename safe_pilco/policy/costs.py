"""Costs (minimised) with pointwise values and exact Gaussian expectations.

Every cost maps a state ``x: (..., D)`` to ``c(x): (...)`` and, for ``x ~ N(mean, cov)``,
returns ``E[c(x)]: (...)`` and optionally ``Var[c(x)]: (...)`` in closed form.
"""

from __future__ import annotations

import abc

import torch
from torch import Tensor

from .._validation import as_tensor, check_finite, check_gaussian, check_last_dims
from ..transforms import StateNormalizer
from .features import StateFeatures


def _weights(weights: object, dim: int, name: str = "weights") -> Tensor:
    W = as_tensor(weights, name)
    if W.dim() == 1:
        W = torch.diag(W)
    if W.shape != (dim, dim):
        raise ValueError(f"{name}: expected shape ({dim}, {dim}) or ({dim},), got {tuple(W.shape)}")
    check_finite(W, name)
    if not torch.allclose(W, W.T, atol=1e-12 * float(W.abs().max().clamp_min(1.0))):
        raise ValueError(f"{name}: expected a symmetric matrix of shape ({dim}, {dim})")
    eig = torch.linalg.eigvalsh(W.to(torch.float64))
    if float(eig[0]) < -1e-10 * max(1.0, float(eig.abs().max())):
        raise ValueError(
            f"{name}: expected a positive semi-definite matrix, smallest eigenvalue {float(eig[0]):.3g}"
        )
    return W


def expected_exp_quadratic(mean: Tensor, cov: Tensor, target: Tensor, W: Tensor) -> Tensor:
    """``E[exp(-½ (x - t)ᵀ W (x - t))]`` for ``x ~ N(mean, cov)``.

    Closed form: ``|I + S W|^{-½} exp(-½ (m - t)ᵀ W (I + S W)⁻¹ (m - t))``; with ``W = G Gᵀ``
    (eigen-factor, valid for positive semi-definite W) this is computed from the SPD matrix
    ``I + Gᵀ S G``. Shapes: ``mean (..., D)``, ``cov (..., D, D)``, ``target (D,)``,
    ``W (D, D)``; returns ``(...)``. Inputs are not validated (the costs' entry points do).

    Example:
        >>> import math, torch
        >>> one = lambda v: torch.tensor([v], dtype=torch.float64)
        >>> e = expected_exp_quadratic(one(1.0), one(0.5)[None], one(0.0), one(2.0)[None])
        >>> # 1-D: (1 + s w)^{-½} exp(-½ w m² / (1 + s w)) with m = 1, s = 0.5, w = 2
        >>> abs(e.item() - math.exp(-0.5) / math.sqrt(2.0)) < 1e-15
        True
    """
    eigval, eigvec = torch.linalg.eigh(W)
    G = eigvec * eigval.clamp_min(0.0).sqrt()  # W = G Gᵀ
    A = G.T @ cov @ G + torch.eye(W.shape[0], dtype=cov.dtype, device=cov.device)
    chol = torch.linalg.cholesky(A)
    d = ((mean - target) @ G)[..., None]  # Gᵀ (m - t)
    w = torch.linalg.solve_triangular(chol, d, upper=False)
    log_det = 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return torch.exp(-0.5 * log_det - 0.5 * w.square().sum((-2, -1)))


class Cost(abc.ABC):
    """A state cost ``c(x)`` with exact Gaussian expectation.

    A subclass sets ``state_dim`` (``D``) and implements :meth:`value` (``x: (..., D) ->
    (...)``) and :meth:`moments` (``E[c]`` and ``Var[c]`` for ``x ~ N(mean, cov)``). Calling a
    cost checks ``x`` and evaluates it; :meth:`expected` checks the Gaussian. Costs add and
    scale: ``a + b`` and ``w * a`` are :class:`CostSum`.

    Example:
        >>> import torch
        >>> cost = QuadraticCost(torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64))
        >>> cost(torch.tensor([[1.0, 2.0]], dtype=torch.float64)).tolist()  # 1² + 2²
        [5.0]
        >>> m, S = torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)
        >>> cost.expected(m, S).item()  # tr(W S)
        2.0
        >>> (3 * cost).expected(m, S).item()
        6.0
    """

    state_dim: int

    @abc.abstractmethod
    def value(self, x: Tensor) -> Tensor:
        """``c(x): (...)`` for ``x: (..., D)`` (unchecked)."""

    @abc.abstractmethod
    def moments(
        self, mean: Tensor, cov: Tensor, with_variance: bool
    ) -> tuple[Tensor, Tensor | None]:
        """``E[c]`` and (if asked) ``Var[c]``, both ``(...)`` (unchecked)."""

    def __call__(self, x: Tensor) -> Tensor:
        x = as_tensor(x, "x")
        check_last_dims(x, "x", (self.state_dim,), f"(..., {self.state_dim})")
        return self.value(x)

    def expected(
        self, mean: Tensor, cov: Tensor, *, return_variance: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """``E[c(x)]`` (and ``Var[c(x)]`` with ``return_variance``) for ``x ~ N(mean, cov)``.

        Shapes: ``mean (..., D)``, ``cov (..., D, D)``; returns ``(...)``. ``ValueError`` naming
        ``mean`` or ``cov`` for a shape mismatch, NaN, or a covariance that is not symmetric
        positive semi-definite.
        """
        mean = as_tensor(mean, "mean")
        cov = as_tensor(cov, "cov", dtype=mean.dtype)
        check_gaussian(mean, cov, self.state_dim, "mean", "cov")
        exp_c, var_c = self.moments(mean, cov, return_variance)
        return (exp_c, var_c) if return_variance else exp_c

    def __add__(self, other: Cost) -> CostSum:
        return CostSum([self, other])

    def __mul__(self, scale: float) -> CostSum:
        return CostSum([self], [scale])

    __rmul__ = __mul__


class SaturatingCost(Cost):
    """``c(x) = 1 - exp(-½ (x - t)ᵀ W (x - t))``, bounded in ``[0, 1]``.

    ``E[c] = 1 - |I + S W|^{-½} exp(-½ (m - t)ᵀ W (I + S W)⁻¹ (m - t))`` and
    ``Var[c] = E[e²] - E[e]²`` with ``e = 1 - c``, where ``E[e²]`` is the same formula with ``2W``.

    Args:
        target: ``(D,)`` target state ``t``.
        weights: ``(D, D)`` positive semi-definite ``W`` (or ``(D,)`` for a diagonal), e.g.
            ``W = I / σ_c²`` for a cost width ``σ_c``.

    Example:
        >>> import math, torch
        >>> cost = SaturatingCost(torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
        >>> m, S = torch.ones(1, dtype=torch.float64), torch.eye(1, dtype=torch.float64)
        >>> exp_c, var_c = cost.expected(m, S, return_variance=True)
        >>> # 1-D, w = s = m = 1: E[c] = 1 - (1 + s w)^{-½} exp(-½ w m² / (1 + s w))
        >>> abs(exp_c.item() - (1 - math.exp(-0.25) / math.sqrt(2))) < 1e-15
        True
        >>> e2 = math.exp(-1 / 3) / math.sqrt(3)  # the same with 2w
        >>> abs(var_c.item() - (e2 - (1 - exp_c.item()) ** 2)) < 1e-15
        True
    """

    def __init__(self, target: Tensor, weights: Tensor) -> None:
        self.target = as_tensor(target, "target")
        if self.target.dim() != 1:
            raise ValueError(f"target: expected shape (D,), got {tuple(self.target.shape)}")
        check_finite(self.target, "target")
        self.state_dim = self.target.shape[0]
        self.weights = _weights(weights, self.state_dim).to(self.target)

    def value(self, x: Tensor) -> Tensor:
        d = x - self.target.to(x)
        return 1.0 - torch.exp(-0.5 * ((d @ self.weights.to(x)) * d).sum(-1))

    def moments(
        self, mean: Tensor, cov: Tensor, with_variance: bool
    ) -> tuple[Tensor, Tensor | None]:
        t, W = self.target.to(mean), self.weights.to(mean)
        e1 = expected_exp_quadratic(mean, cov, t, W)
        if not with_variance:
            return 1.0 - e1, None
        e2 = expected_exp_quadratic(mean, cov, t, 2.0 * W)
        return 1.0 - e1, (e2 - e1.square()).clamp_min(0.0)


class QuadraticCost(Cost):
    """``c(x) = (x - t)ᵀ W (x - t)``.

    ``E[c] = tr(W S) + (m - t)ᵀ W (m - t)`` and
    ``Var[c] = 2 tr(W S W S) + 4 (m - t)ᵀ W S W (m - t)``.

    Args:
        target: ``(D,)`` target state ``t``.
        weights: ``(D, D)`` positive semi-definite ``W`` (or ``(D,)`` for a diagonal).

    Example:
        >>> import torch
        >>> cost = QuadraticCost(torch.zeros(1, dtype=torch.float64), torch.tensor([2.0], dtype=torch.float64))
        >>> m, S = torch.ones(1, dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64)
        >>> exp_c, var_c = cost.expected(m, S, return_variance=True)
        >>> exp_c.item(), var_c.item()  # w s + w m² = 3; 2 w² s² + 4 m² w² s = 10
        (3.0, 10.0)
    """

    def __init__(self, target: Tensor, weights: Tensor) -> None:
        self.target = as_tensor(target, "target")
        if self.target.dim() != 1:
            raise ValueError(f"target: expected shape (D,), got {tuple(self.target.shape)}")
        check_finite(self.target, "target")
        self.state_dim = self.target.shape[0]
        self.weights = _weights(weights, self.state_dim).to(self.target)

    def value(self, x: Tensor) -> Tensor:
        d = x - self.target.to(x)
        return ((d @ self.weights.to(x)) * d).sum(-1)

    def moments(
        self, mean: Tensor, cov: Tensor, with_variance: bool
    ) -> tuple[Tensor, Tensor | None]:
        W = self.weights.to(mean)
        d = mean - self.target.to(mean)
        WS = W @ cov
        exp_c = WS.diagonal(dim1=-2, dim2=-1).sum(-1) + ((d @ W) * d).sum(-1)
        if not with_variance:
            return exp_c, None
        WSWS = WS @ WS
        dW = d @ W
        var_c = (
            2.0 * WSWS.diagonal(dim1=-2, dim2=-1).sum(-1)
            + 4.0 * ((dW[..., None, :] @ cov @ dW[..., :, None])[..., 0, 0])
        )
        return exp_c, var_c


class CostSum(Cost):
    """``c(x) = Σ_k w_k c_k(x)`` over costs on the same state.

    The expectation is the weighted sum of the parts' expectations. The variance needs the
    cross-moments of the parts; it is exact for sums of :class:`SaturatingCost` (the product of
    two Gaussian-shaped terms is Gaussian-shaped) and of a single part of any kind. Other
    combinations raise :class:`NotImplementedError` when the variance is asked for.

    Args:
        costs: the parts ``c_k`` (nested sums are flattened), all on the same ``D``.
        weights: ``w_k`` (default 1 each).

    Example:
        >>> import torch
        >>> one = torch.ones(1, dtype=torch.float64)
        >>> a, b = SaturatingCost(0 * one, one), SaturatingCost(one, 4 * one)
        >>> m, S = 0.5 * one, 0.2 * torch.eye(1, dtype=torch.float64)
        >>> total = CostSum([a, b], [1.0, 2.0])
        >>> bool(torch.isclose(total.expected(m, S), a.expected(m, S) + 2 * b.expected(m, S)))
        True
        >>> x = torch.linspace(-1, 2, 5, dtype=torch.float64)[:, None]
        >>> bool(torch.allclose(total(x), a(x) + 2 * b(x)))
        True
    """

    def __init__(self, costs: list[Cost], weights: list[float] | None = None) -> None:
        flat_costs: list[Cost] = []
        flat_weights: list[float] = []
        weights = [1.0] * len(costs) if weights is None else list(weights)
        if len(weights) != len(costs):
            raise ValueError(f"weights: expected {len(costs)} values, got {len(weights)}")
        for cost, w in zip(costs, weights, strict=True):
            if isinstance(cost, CostSum):
                flat_costs.extend(cost.costs)
                flat_weights.extend(w * v for v in cost.weights)
            else:
                flat_costs.append(cost)
                flat_weights.append(float(w))
        dims = {c.state_dim for c in flat_costs}
        if len(dims) != 1:
            raise ValueError(
                f"costs: expected parts on the same state dimension, got {sorted(dims)}"
            )
        self.costs, self.weights = flat_costs, flat_weights
        self.state_dim = dims.pop()

    def value(self, x: Tensor) -> Tensor:
        return sum(w * c.value(x) for c, w in zip(self.costs, self.weights, strict=True))

    def moments(
        self, mean: Tensor, cov: Tensor, with_variance: bool
    ) -> tuple[Tensor, Tensor | None]:
        parts = [c.moments(mean, cov, with_variance) for c in self.costs]
        exp_c = sum(w * p[0] for p, w in zip(parts, self.weights, strict=True))
        if not with_variance:
            return exp_c, None
        if len(self.costs) == 1:
            return exp_c, self.weights[0] ** 2 * parts[0][1]
        if not all(isinstance(c, SaturatingCost) for c in self.costs):
            raise NotImplementedError(
                "CostSum variance: exact only for sums of SaturatingCost; got "
                + ", ".join(type(c).__name__ for c in self.costs)
            )
        # c = Σ w_k (1 - e_k): Var[c] = Σ_jk w_j w_k Cov[e_j, e_k] with
        # E[e_j e_k] = E[exp(-½ (x - t_j)ᵀW_j(x - t_j) - ½ (x - t_k)ᵀW_k(x - t_k))].
        e_means = [1.0 - p[0] for p in parts]
        var_c = torch.zeros_like(exp_c)
        for j, cj in enumerate(self.costs):
            for k, ck in enumerate(self.costs):
                assert isinstance(cj, SaturatingCost) and isinstance(ck, SaturatingCost)
                Wj, Wk = cj.weights.to(mean), ck.weights.to(mean)
                tj, tk = cj.target.to(mean), ck.target.to(mean)
                Wjk = Wj + Wk
                # Complete the square: the exponent is -½ (x - t)ᵀ Wjk (x - t) - ½ κ.
                rhs = Wj @ tj + Wk @ tk
                # gelsd (SVD): rank-deficient W is common (a cost on some coordinates only).
                t = torch.linalg.lstsq(Wjk, rhs[:, None], driver="gelsd").solution[:, 0]
                kappa = tj @ Wj @ tj + tk @ Wk @ tk - t @ Wjk @ t
                e_jk = torch.exp(-0.5 * kappa) * expected_exp_quadratic(mean, cov, t, Wjk)
                var_c = var_c + self.weights[j] * self.weights[k] * (e_jk - e_means[j] * e_means[k])
        return exp_c, var_c.clamp_min(0.0)


class FeatureCost(Cost):
    """A cost defined on state features ``φ(x)`` (e.g. ``[x, sin θ, cos θ]``), evaluated on ``x``.

    ``E[c(φ(x))]`` uses the exact moments of ``φ`` (:meth:`StateFeatures.moments`); the result is
    exact when ``cost`` is quadratic-form based and ``φ`` Gaussian-matched, i.e. the same
    moment-matching approximation PILCO uses for its trigonometric cost features.

    Args:
        cost: a cost on the ``D + 2K`` features.
        features: the :class:`~safe_pilco.policy.features.StateFeatures` of the ``D``-dim state.

    Example:
        >>> import math, torch
        >>> from safe_pilco.policy.features import StateFeatures
        >>> f = StateFeatures(1, angle_dims=(0,))  # φ = [θ, sin θ, cos θ]
        >>> target = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        >>> cost = FeatureCost(QuadraticCost(target, [0.0, 0.0, 1.0]), f)  # (cos θ - 1)²
        >>> s = 0.5  # θ ~ N(0, s): E[cos θ] = e^{-s/2}, E[cos² θ] = (1 + e^{-2s}) / 2
        >>> exact = (1 + math.exp(-2 * s)) / 2 - 2 * math.exp(-s / 2) + 1
        >>> m, S = torch.zeros(1, dtype=torch.float64), s * torch.eye(1, dtype=torch.float64)
        >>> abs(cost.expected(m, S).item() - exact) < 1e-15
        True
    """

    def __init__(self, cost: Cost, features: StateFeatures) -> None:
        if cost.state_dim != features.feature_dim:
            raise ValueError(
                f"cost: expected state_dim {features.feature_dim} (the features), got {cost.state_dim}"
            )
        self.cost, self.features = cost, features
        self.state_dim = features.state_dim

    def value(self, x: Tensor) -> Tensor:
        return self.cost.value(self.features.features(x))

    def moments(
        self, mean: Tensor, cov: Tensor, with_variance: bool
    ) -> tuple[Tensor, Tensor | None]:
        m_phi, s_phi, _ = self.features.moments(mean, cov)
        return self.cost.moments(m_phi, s_phi, with_variance)


class NormalizedCost(Cost):
    """A raw-unit cost evaluated on normalised states ``z`` (exact: the map is affine).

    ``c_z(z) = c(scale ∘ z + offset)``; for ``z ~ N(m, S)`` the raw state is
    ``N(scale ∘ m + offset, diag(scale) S diag(scale))``
    (:meth:`~safe_pilco.transforms.StateNormalizer.to_raw_gaussian`).

    Example:
        >>> import torch
        >>> from safe_pilco.transforms import StateNormalizer
        >>> raw = QuadraticCost(torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))  # x²
        >>> norm = StateNormalizer([1.0], [2.0])  # x = 2 z + 1 (lists become float64)
        >>> cost = NormalizedCost(raw, norm)
        >>> m, S = torch.zeros(1, dtype=torch.float64), torch.eye(1, dtype=torch.float64)
        >>> cost.expected(m, S).item()  # E[(2 z + 1)²], z ~ N(0, 1)
        5.0
    """

    def __init__(self, cost: Cost, normalizer: StateNormalizer) -> None:
        if cost.state_dim != normalizer.state_dim:
            raise ValueError(
                f"cost: expected state_dim {normalizer.state_dim}, got {cost.state_dim}"
            )
        self.cost, self.normalizer = cost, normalizer
        self.state_dim = cost.state_dim

    def value(self, x: Tensor) -> Tensor:
        return self.cost.value(self.normalizer.to_raw(x))

    def moments(
        self, mean: Tensor, cov: Tensor, with_variance: bool
    ) -> tuple[Tensor, Tensor | None]:
        return self.cost.moments(*self.normalizer.to_raw_gaussian(mean, cov), with_variance)
