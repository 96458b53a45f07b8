"""Sampled verification of a policy: whole trajectories drawn from the GP posterior, and an
exact binomial bound on their violation rate.

Moment matching replaces the state distribution by a Gaussian at every step; where the true
predictive distribution is wide, skewed or multimodal, the moment-matched risk can be far from
what the same model predicts. This module checks it with the model itself: ``S`` functions are
drawn from the GP posterior by *pathwise conditioning* (Wilson et al. 2020, "Efficiently
sampling functions from Gaussian process posteriors"),

    f_s(x) = Σ_j w_sj φ_sj(x) + k(x, X) (K + σ²_n I)⁻¹ (y - Φ_s(X) w_s - ε_s),

with random Fourier features ``φ_sj(x) = σ_f √(2/J) cos(ω_sjᵀ x + b_sj)``,
``ω_sj ~ N(0, Λ⁻¹)``, ``b_sj ~ U(0, 2π)``, ``w_sj ~ N(0, 1)``, ``ε_s ~ N(0, σ²_n I)``, one
independent draw of the features per sample and output. Each ``f_s`` is one function, used at
every step of its trajectory, so the trajectories are consistent along the horizon (independent
draws at every step would forget that the same function was seen before). Because the features
are drawn afresh for every sample, the mean and covariance of the sampled values at any finite
set of inputs equal the exact posterior ones in expectation over the samples.

The trajectories follow the latent dynamics exactly as moment matching does: ``z_{t+1} = z_t +
f(φ(z_t), π(z_t))`` in normalised units, from ``z_0 ~ N(m_0, S_0)``. A trajectory violates when
``g(x_t) > 0`` for any constraint at any step ``t = 1..T`` (raw units). The violation rate is
reported with the exact Clopper–Pearson upper bound at a stated confidence.

:class:`SampledVerifier` is the check Safe-PILCO runs before a policy may be executed
(``safety.verify = "samples"``): a candidate passes when the upper bound is below ``ε``.

Only the exact GP (:class:`~safe_pilco.models.MGPR`) is sampled; a sparse GP raises a
``ValueError`` (the experiment configuration refuses ``safety.verify = "samples"`` with a model
that can become sparse).

Cost: the functions' construction evaluates ``S·D·J`` random features at the ``n`` data points
(``O(S D J n)``), each step ``O(S D (J E + n))``; ``benchmarks/bench_sampling.py`` times it
against the policy search it verifies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from scipy.stats import beta
from torch import Tensor

from ..models import MGPR, SparseMGPR
from ..pilco import PILCO
from ..policy.features import StateFeatures
from ..transforms import StateNormalizer
from .constraints import Constraint

__all__ = [
    "GPFunctionSamples",
    "SampledRisk",
    "SampledVerifier",
    "clopper_pearson_upper",
    "sample_trajectories",
    "sampled_risk",
]


def clopper_pearson_upper(violations: int, samples: int, confidence: float = 0.95) -> float:
    """The exact one-sided Clopper–Pearson upper bound on a binomial rate.

    With ``k`` violations in ``S`` samples, the bound ``p̄`` solves ``P(Bin(S, p̄) <= k) =
    1 - confidence``: ``p̄ = Beta⁻¹(confidence; k + 1, S - k)``, and ``p̄ = 1`` when ``k = S``.

    Example:
        >>> round(clopper_pearson_upper(0, 1000, 0.95), 6)  # the "rule of three": ~ 3 / S
        0.002991
    """
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"samples: expected an integer >= 1, got {samples!r}")
    if not (isinstance(violations, int) and 0 <= violations <= samples):
        raise ValueError(f"violations: expected an integer in [0, {samples}], got {violations!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected 0 < confidence < 1, got {confidence}")
    if violations == samples:
        return 1.0
    return float(beta.ppf(confidence, violations + 1, samples - violations))


class GPFunctionSamples:
    """``S`` functions drawn from the posterior of an exact multi-output GP (pathwise
    conditioning with ``J`` random Fourier features per sample and output).

    Args:
        model: the exact GP (``X: (n, E)``, ``D`` outputs).
        samples: ``S``.
        features: ``J`` random features per sample and output.
        generator: the random source (seeded for reproducible draws).

    Calling the object on ``x: (S, E)`` (one input per sample) returns ``f_s(x_s): (S, D)``.

    Example:
        >>> import torch
        >>> X = torch.linspace(-2, 2, 8, dtype=torch.float64)[:, None]
        >>> gp = MGPR(X, torch.sin(X), noise_variance=torch.tensor([1e-4]))
        >>> f = GPFunctionSamples(gp, 2000, generator=torch.Generator().manual_seed(0))
        >>> values = f(torch.full((2000, 1), 0.5, dtype=torch.float64))
        >>> mean, _ = gp.predict(torch.tensor([[0.5]], dtype=torch.float64))
        >>> bool(abs(values.mean() - mean[0, 0]) < 0.01)
        True
    """

    def __init__(
        self,
        model: MGPR,
        samples: int,
        features: int = 256,
        *,
        generator: torch.Generator | None = None,
    ) -> None:
        if isinstance(model, SparseMGPR):
            raise ValueError(
                "model: sampled verification draws functions from the exact GP posterior; a "
                "SparseMGPR (FITC) is not supported"
            )
        if not (isinstance(samples, int) and samples >= 1):
            raise ValueError(f"samples: expected an integer >= 1, got {samples!r}")
        if not (isinstance(features, int) and features >= 1):
            raise ValueError(f"features: expected an integer >= 1, got {features!r}")
        with torch.no_grad():
            X, Y = model.X.detach(), model.Y.detach()
            ell = model.lengthscales.detach()  # (D, E)
            sf2 = model.signal_variance.detach()  # (D,)
            sn2 = model.noise_variance.detach()  # (D,)
        dtype, device = X.dtype, X.device
        (n, E), D, J, S = X.shape, Y.shape[1], features, samples
        draw = {"generator": generator, "dtype": dtype}
        omega = torch.randn(S, D, J, E, **draw).to(device) / ell[None, :, None, :]
        self.omega_t = omega.permute(3, 0, 1, 2).contiguous()  # (E, S, D, J): ω_sdj, by input
        del omega
        self.phase = (2 * math.pi * torch.rand(S, D, J, **draw)).to(device)
        self.weights = torch.randn(S, D, J, **draw).to(device)
        self.amplitude = (sf2 * 2.0 / J).sqrt()  # (D,)
        self.X, self.ell, self.log_sf2 = X, ell, sf2.log()
        self.scaled_X = X[None] / ell[:, None, :]  # (D, n, E): X / ℓ_d
        self.sq_X = self.scaled_X.square().sum(-1)  # (D, n)
        noise = torch.randn(S, D, n, **draw).to(device) * sn2[None, :, None].sqrt()
        # the prior functions at the data, in blocks of samples ((S, D, n, J) would not fit)
        block = max(1, int(2**22 // (D * n * J)))
        buffer = torch.empty(min(block, S) * D * J, n, dtype=dtype, device=device)  # reused
        prior_at_X = torch.cat(
            [self._prior_at_data(slice(s0, s0 + block), buffer) for s0 in range(0, S, block)]
        )  # (S, D, n)
        residual = Y.T[None] - prior_at_X - noise  # (S, D, n)
        inv_k = model.posterior_terms().inv_k  # (D, n, n): (K + σ²_n I)⁻¹
        # (D, S, n): the update weights, output-major for the kernel products of __call__
        self.update = torch.bmm(residual.transpose(0, 1), inv_k.transpose(1, 2))

    def _prior_at_data(self, rows: slice, buffer: Tensor) -> Tensor:
        """``Σ_j w_sj φ_sj(X)`` at the data ``X: (n, E)`` for the samples ``rows``: ``(s, D, n)``
        (one matrix product over every sample, output and feature into ``buffer``, a reused
        ``(>= s·D·J, n)`` tensor, then the cosine in place)."""
        omega_t, phase, weights = self.omega_t[:, rows], self.phase[rows], self.weights[rows]
        E, s, D, J = omega_t.shape
        out = buffer[: s * D * J]
        torch.mm(omega_t.reshape(E, -1).T, self.X.T.contiguous(), out=out)
        proj = out.view(s, D, J, -1)
        proj.add_(phase[..., None]).cos_()  # (s, D, J, n)
        values = torch.bmm(weights.reshape(s * D, 1, J), proj.view(s * D, J, -1))
        return self.amplitude[None, :, None] * values.view(s, D, -1)

    def _prior(self, x: Tensor) -> Tensor:
        """``Σ_j w_sj φ_sj(x_s)`` for one input per sample, ``x: (S, E)``; returns ``(S, D)``."""
        proj = self.phase.clone()  # (S, D, J): b_sdj + Σ_e ω_sdje x_se
        for e in range(x.shape[1]):
            proj.addcmul_(self.omega_t[e], x[:, e, None, None])
        return self.amplitude * (self.weights * proj.cos_()).sum(-1)

    def __call__(self, x: Tensor) -> Tensor:
        """``f_s(x_s)`` for ``x: (S, E)``; returns ``(S, D)``.

        The cross-kernel ``k_d(x_s, X) = σ²_f exp(-½ |x̃_s - X̃|²)`` (``x̃ = x / ℓ_d``) is
        formed from ``|x̃|² + |X̃|² - 2 x̃ X̃ᵀ``, one matrix product per output.
        """
        scaled = x[None] / self.ell[:, None, :]  # (D, S, E)
        sq = (
            scaled.square().sum(-1)[..., None]
            + self.sq_X[:, None, :]
            - 2.0 * torch.bmm(scaled, self.scaled_X.transpose(1, 2))
        ).clamp_min_(0.0)  # (D, S, n)
        k = torch.exp(self.log_sf2[:, None, None] - 0.5 * sq)
        return self._prior(x) + (k * self.update).sum(-1).T


def sample_trajectories(
    pilco: PILCO,
    samples: int,
    *,
    features: int = 256,
    generator: torch.Generator | None = None,
) -> Tensor:
    """``S`` trajectories of ``pilco``'s policy on functions drawn from its GP posterior.

    Each trajectory starts from ``z_0 ~ N(m_0, S_0)`` (the problem's initial distribution; one)
    and follows ``z_{t+1} = z_t + f_s([φ(z_t)_model, π(φ(z_t)_policy)])`` with its own function
    ``f_s`` (:class:`GPFunctionSamples`), ``t = 0..T-1``, in the problem's (normalised) units.

    Returns:
        ``(S, T + 1, D)`` sampled states (index 0: the initial state).

    Example:
        >>> # see tests/safety/test_sampling.py for a complete problem
    """
    mean, cov = pilco.initial_mean, pilco.initial_cov
    if mean.dim() != 1:
        raise ValueError(
            f"pilco: expected one initial state distribution (mean (D,)), got {tuple(mean.shape)}"
        )
    D = mean.shape[0]
    feats = pilco.features if pilco.features is not None else StateFeatures.identity(D)
    functions = GPFunctionSamples(pilco.model, samples, features, generator=generator)
    with torch.no_grad():
        root = torch.linalg.cholesky(cov + 1e-12 * torch.eye(D, dtype=cov.dtype))
        noise = torch.randn(samples, D, generator=generator, dtype=mean.dtype).to(mean.device)
        z = mean + noise @ root.T
        states = [z]
        for _ in range(pilco.horizon):
            u = pilco.controller(feats.policy_input(z))
            z = z + functions(feats.model_input(z, u))
            states.append(z)
    return torch.stack(states, dim=1)


@dataclass
class SampledRisk:
    """The violation rate of sampled trajectories.

    Attributes:
        violating: trajectories with ``g(x_t) > 0`` for some constraint and step ``t >= 1``.
        samples: trajectories drawn.
        confidence: the confidence of ``upper_bound``.
        upper_bound: the Clopper–Pearson upper bound on the violation probability.
        per_step: ``(T,)`` fraction of trajectories violating at step ``t = 1..T``.

    Example:
        >>> import torch
        >>> risk = SampledRisk(violating=3, samples=200, confidence=0.95, upper_bound=0.04,
        ...                    per_step=torch.zeros(5, dtype=torch.float64))
        >>> risk.estimate, tuple(risk.per_step.shape)
        (0.015, (5,))
    """

    violating: int
    samples: int
    confidence: float
    upper_bound: float
    per_step: Tensor

    @property
    def estimate(self) -> float:
        """The violation rate ``violating / samples``."""
        return self.violating / self.samples


def sampled_risk(
    trajectories: Tensor,
    constraints: Sequence[Constraint],
    *,
    normalizer: StateNormalizer | None = None,
    confidence: float = 0.95,
) -> SampledRisk:
    """The violation rate of ``trajectories: (S, T + 1, D)`` under ``constraints`` (raw units;
    the trajectories are mapped back with ``normalizer`` when given), with its Clopper–Pearson
    upper bound. Step 0 (the initial state) is not counted, as in the moment-matched risk; a
    state that is not finite counts as a violation.

    Example:
        >>> import torch
        >>> from safe_pilco.safety.constraints import HalfspaceConstraint
        >>> paths = torch.tensor([[[0.0], [0.5]], [[0.0], [1.5]]], dtype=torch.float64)
        >>> risk = sampled_risk(paths, [HalfspaceConstraint([1.0], 1.0)])  # x <= 1 safe
        >>> risk.violating, risk.samples
        (1, 2)
    """
    if not constraints:
        raise ValueError("constraints: expected at least one constraint")
    states = trajectories[:, 1:]
    if normalizer is not None:
        states = normalizer.to_raw(states)
    # a state that is not finite (a diverged sample) counts as a violation: never as safe
    unsafe = ~torch.isfinite(states).all(-1)
    for c in constraints:
        unsafe |= c.value(states) > 0
    violating = int(unsafe.any(-1).sum())
    S = int(states.shape[0])
    return SampledRisk(
        violating,
        S,
        confidence,
        clopper_pearson_upper(violating, S, confidence),
        unsafe.double().mean(0),
    )


class SampledVerifier:
    """Sampled verification of a policy: ``S`` whole trajectories on functions drawn from the GP
    posterior (:func:`sample_trajectories`), their violation rate and its Clopper–Pearson upper
    bound (:func:`sampled_risk`).

    A check is reproducible: call ``draw`` seeds its own generator from ``(seed, draw)``, so the
    same policy, model, seed and draw give the same :class:`SampledRisk`.

    Args:
        constraints: the constraints, in raw state units.
        samples: ``S`` trajectories per check.
        confidence: the confidence of the upper bound, in ``(0, 1)``.
        features: ``J`` random Fourier features per sample and output.
        normalizer: the map from the problem's (normalised) units back to raw units.
        seed: the base seed of the draws.

    Example:
        >>> import torch
        >>> from safe_pilco import LinearController, PILCO, SaturatingCost
        >>> from safe_pilco.safety.constraints import HalfspaceConstraint
        >>> xu = torch.linspace(-1, 1, 12, dtype=torch.float64)[:, None].repeat(1, 2)
        >>> gp = MGPR(xu, 0.1 * xu[:, 1:], noise_variance=torch.tensor([1e-4]))
        >>> one = torch.ones(1, dtype=torch.float64)
        >>> pilco = PILCO(gp, LinearController(1, 1, 1.0), SaturatingCost(0 * one, one), 3,
        ...               0 * one, 0.01 * torch.eye(1, dtype=torch.float64))
        >>> verify = SampledVerifier([HalfspaceConstraint([1.0], 5.0)], samples=200, seed=1)
        >>> risk = verify(pilco, draw=0)  # x <= 5 is never left in 3 small steps
        >>> risk.violating, round(risk.upper_bound, 4)  # 1 - 0.05 ** (1 / 200)
        (0, 0.0149)
    """

    def __init__(
        self,
        constraints: Sequence[Constraint],
        samples: int = 1000,
        confidence: float = 0.95,
        *,
        features: int = 256,
        normalizer: StateNormalizer | None = None,
        seed: int = 0,
    ) -> None:
        if not constraints:
            raise ValueError("constraints: expected at least one constraint")
        if not (isinstance(samples, int) and samples >= 1):
            raise ValueError(f"samples: expected an integer >= 1, got {samples!r}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence: expected 0 < confidence < 1, got {confidence}")
        if not (isinstance(features, int) and features >= 1):
            raise ValueError(f"features: expected an integer >= 1, got {features!r}")
        self.constraints = list(constraints)
        self.samples, self.confidence, self.features = samples, float(confidence), features
        self.normalizer, self.seed = normalizer, int(seed)

    def __call__(self, pilco: PILCO, draw: int = 0) -> SampledRisk:
        """The sampled risk of ``pilco``'s current policy under its model (draw ``draw``)."""
        generator = torch.Generator().manual_seed((self.seed * 1_000_003 + draw) % (2**63 - 1))
        paths = sample_trajectories(
            pilco, self.samples, features=self.features, generator=generator
        )
        return sampled_risk(
            paths, self.constraints, normalizer=self.normalizer, confidence=self.confidence
        )
