"""The pilco-matlab conventions of the GP models (docs/porting.md), checked on numbers.

Each expected value is computed here from the textbook formulas in pilco-matlab's own
parametrisation (log standard deviations, ``D`` inputs and ``E`` outputs in its names), not by
the package: the GP posterior and evidence by dense solves, gp0's ``V = inv(s) * Cov[x, f]`` by
its closed form.
"""

from __future__ import annotations

import math

import pytest
import torch

from safe_pilco import MGPR, SparseMGPR
from safe_pilco.moments.se import se_moment_match_factor

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")

N_IN, N_OUT = 3, 2  # safe_pilco's E (inputs) and D (outputs); pilco-matlab calls them D and E


def _data(n: int = 15, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(n, N_IN, generator=gen, dtype=DT)
    Y = torch.stack([torch.sin(X[:, 0]) + 0.3 * X[:, 1], torch.cos(X[:, 2]) * X[:, 0]], -1)
    return X, Y + 0.05 * torch.randn(n, N_OUT, generator=gen, dtype=DT)


def _hyp() -> torch.Tensor:
    """pilco-matlab's ``dynmodel.hyp``: ``(inputs + 2, outputs)``, ``[log ℓ; log σ_f; log σ_n]``."""
    stds = [[0.8, 1.3], [1.5, 0.9], [0.7, 2.0], [1.2, 0.6], [0.08, 0.05]]
    return torch.tensor(stds, dtype=DT).log()


def _direct_posterior(
    X: torch.Tensor, Y: torch.Tensor, hyp: torch.Tensor, x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean, latent variance ``(m, outputs)`` and log evidence ``(outputs,)`` from ``hyp``."""
    E = X.shape[1]
    means, variances, evidences = [], [], []
    for a in range(Y.shape[1]):
        ell, sf, sn = hyp[:E, a].exp(), hyp[E, a].exp(), hyp[E + 1, a].exp()

        def k(p: torch.Tensor, q: torch.Tensor, ell=ell, sf=sf) -> torch.Tensor:
            d = (p[:, None, :] - q[None, :, :]) / ell
            return sf**2 * torch.exp(-0.5 * d.square().sum(-1))

        K = k(X, X) + sn**2 * torch.eye(X.shape[0], dtype=DT)
        ks = k(x, X)
        alpha = torch.linalg.solve(K, Y[:, a])
        means.append(ks @ alpha)
        variances.append(sf**2 - (ks * torch.linalg.solve(K, ks.T).T).sum(-1))
        evidences.append(
            -0.5 * Y[:, a] @ alpha
            - 0.5 * torch.linalg.slogdet(K)[1]
            - 0.5 * X.shape[0] * math.log(2 * math.pi)
        )
    return torch.stack(means, -1), torch.stack(variances, -1), torch.stack(evidences)


# ------------------------------------------------------------ hyperparameters as log std
def test_log_std_hyperparameters_give_the_same_gp_as_the_textbook_formulas() -> None:
    X, Y = _data()
    hyp = _hyp()
    gp = MGPR.from_pilco_matlab(X, Y, hyp)
    E = N_IN
    torch.testing.assert_close(gp.lengthscales, hyp[:E].T.exp(), rtol=1e-14, atol=0)
    torch.testing.assert_close(gp.signal_variance, (2 * hyp[E]).exp(), rtol=1e-14, atol=0)
    torch.testing.assert_close(gp.noise_variance, (2 * hyp[E + 1]).exp(), rtol=1e-12, atol=0)
    x = torch.randn(6, E, generator=torch.Generator().manual_seed(1), dtype=DT)
    mean, var, evidence = _direct_posterior(X, Y, hyp, x)
    got_mean, got_var = gp.predict(x)
    torch.testing.assert_close(got_mean, mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got_var, var, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(gp.log_marginal_likelihood().detach(), evidence, rtol=1e-10, atol=0)


def test_pilco_matlab_hyp_is_the_inverse() -> None:
    X, Y = _data()
    hyp = _hyp()
    torch.testing.assert_close(MGPR.from_pilco_matlab(X, Y, hyp).pilco_matlab_hyp(), hyp)
    gp = MGPR(X, Y, lengthscales=[0.5, 2.0, 4.0], signal_variance=[9.0, 0.25], noise_variance=0.01)
    expected = torch.tensor(
        [[0.5, 0.5], [2.0, 2.0], [4.0, 4.0], [3.0, 0.5], [0.1, 0.1]], dtype=DT
    ).log()
    torch.testing.assert_close(gp.pilco_matlab_hyp(), expected, rtol=1e-14, atol=1e-14)


def test_a_single_output_takes_a_hyp_vector() -> None:
    X, Y = _data()
    hyp = _hyp()[:, 0]
    gp = MGPR.from_pilco_matlab(X, Y[:, :1], hyp)
    torch.testing.assert_close(gp.pilco_matlab_hyp()[:, 0], hyp)


# ------------------------------------------------------------------------------- naming
def test_inputs_are_e_and_outputs_d_the_reverse_of_pilco_matlab() -> None:
    """safe_pilco: ``X (n, E)``, ``Y (n, D)``, ``lengthscales (D, E)``, ``Cov[x, f] (E, D)``;
    pilco-matlab's ``hyp`` is ``(E + 2, D)`` in these names and its ``V`` is ``(E, D)``."""
    X, Y = _data()
    gp = MGPR.from_pilco_matlab(X, Y, _hyp())
    assert (gp.input_dim, gp.output_dim) == (N_IN, N_OUT)
    assert gp.lengthscales.shape == (N_OUT, N_IN)
    assert gp.pilco_matlab_hyp().shape == (N_IN + 2, N_OUT)
    m = torch.zeros(N_IN, dtype=DT)
    mean, cov, cross = gp.moment_match(m, 0.1 * torch.eye(N_IN, dtype=DT))
    assert (mean.shape, cov.shape, cross.shape) == ((N_OUT,), (N_OUT, N_OUT), (N_IN, N_OUT))
    with pytest.raises(ValueError, match=r"^hyp: expected shape \(E \+ 2, D\) = \(5, 2\)"):
        MGPR.from_pilco_matlab(X, Y, _hyp().T)  # transposed: (outputs, inputs + 2)


# ---------------------------------------------------------------- V = S⁻¹ Cov[x, f]
def _direct_gp0_v(
    X: torch.Tensor, Y: torch.Tensor, hyp: torch.Tensor, m: torch.Tensor, S: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """pilco-matlab's ``gp0`` mean ``M (outputs,)`` and ``V = inv(s) * Cov[x, f]: (inputs,
    outputs)``: ``V_a = (S + Λ_a)⁻¹ Σ_i β_ai q_ai (x_i - m)``."""
    E = X.shape[1]
    M, V = [], []
    for a in range(Y.shape[1]):
        ell, sf, sn = hyp[:E, a].exp(), hyp[E, a].exp(), hyp[E + 1, a].exp()
        lam = torch.diag(ell.square())
        d = (X[:, None, :] - X[None, :, :]) / ell
        K = sf**2 * torch.exp(-0.5 * d.square().sum(-1)) + sn**2 * torch.eye(X.shape[0], dtype=DT)
        beta = torch.linalg.solve(K, Y[:, a])
        nu = X - m
        inv = torch.linalg.inv(S + lam)
        q = (
            sf**2
            / torch.linalg.det(S @ torch.linalg.inv(lam) + torch.eye(E, dtype=DT)).sqrt()
            * torch.exp(-0.5 * ((nu @ inv) * nu).sum(-1))
        )
        M.append(beta @ q)
        V.append(inv @ (nu.T @ (beta * q)))
    return torch.stack(M), torch.stack(V, -1)


def test_cross_covariance_is_s_times_pilco_matlabs_v() -> None:
    X, Y = _data()
    hyp = _hyp()
    gp = MGPR.from_pilco_matlab(X, Y, hyp)
    m = torch.tensor([0.2, -0.4, 0.1], dtype=DT)
    S = torch.tensor([[0.3, 0.05, 0.0], [0.05, 0.2, -0.04], [0.0, -0.04, 0.25]], dtype=DT)
    M_direct, V_direct = _direct_gp0_v(X, Y, hyp, m, S)
    mean, _, cross = gp.moment_match(m, S)
    torch.testing.assert_close(mean, M_direct, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(cross, S @ V_direct, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(torch.linalg.solve(S, cross), V_direct, rtol=1e-8, atol=1e-10)
    _, _, factor = se_moment_match_factor(m, S, gp.posterior_terms())
    torch.testing.assert_close(factor, V_direct, rtol=1e-9, atol=1e-11)


# ---------------------------------------------------------------- fixed noise, noise_floor
def test_a_noise_std_of_1e_3_needs_a_lower_floor() -> None:
    X, Y = _data()
    with pytest.raises(ValueError, match=r"^noise_variance: expected values > noise_floor = 1e-06"):
        MGPR(X, Y, noise_variance=1e-6)  # σ_n = 1e-3, the default floor
    gp = MGPR(X, Y, noise_variance=1e-6, noise_floor=1e-8)
    torch.testing.assert_close(
        gp.noise_variance, torch.full((N_OUT,), 1e-6, dtype=DT), rtol=1e-12, atol=0
    )


def test_from_pilco_matlab_lowers_the_floor_for_a_small_fixed_noise() -> None:
    X, Y = _data()
    hyp = _hyp()
    hyp[-1] = math.log(1e-3)  # σ_n = 1e-3 for both outputs
    gp = MGPR.from_pilco_matlab(X, Y, hyp)
    assert gp.noise_floor == pytest.approx(0.5e-6, rel=1e-12)
    torch.testing.assert_close(
        gp.noise_variance, torch.full((N_OUT,), 1e-6, dtype=DT), rtol=1e-12, atol=0
    )
    x = torch.randn(4, N_IN, generator=torch.Generator().manual_seed(2), dtype=DT)
    mean, var, _ = _direct_posterior(X, Y, hyp, x)
    got_mean, got_var = gp.predict(x)
    torch.testing.assert_close(got_mean, mean, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(got_var, var, rtol=1e-6, atol=1e-9)
    assert MGPR.from_pilco_matlab(X, Y, _hyp()).noise_floor == 1e-6  # a larger noise: the default
    with pytest.raises(ValueError, match="noise_floor"):
        MGPR.from_pilco_matlab(X, Y, hyp, noise_floor=2e-6)  # an explicit floor is kept


def test_sparse_from_pilco_matlab_with_the_data_as_inducing_inputs_is_exact() -> None:
    X, Y = _data(n=10)
    hyp = _hyp()
    sparse = SparseMGPR.from_pilco_matlab(X, Y, hyp, inducing=X, jitter=0.0)
    x = torch.randn(5, N_IN, generator=torch.Generator().manual_seed(3), dtype=DT)
    mean, var, evidence = _direct_posterior(X, Y, hyp, x)
    got_mean, got_var = sparse.predict(x)
    torch.testing.assert_close(got_mean, mean, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(got_var, var, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(
        sparse.log_marginal_likelihood().detach(), evidence, rtol=1e-8, atol=0
    )
