"""Tests of safe_pilco.models.evidence: the SE-ARD log evidence and its analytic gradient."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from safe_pilco.models.evidence import se_log_evidence

DT = torch.float64


def _problem(n: int = 12, E: int = 3, D: int = 2, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    X = 2.0 * torch.randn(n, E, generator=gen, dtype=DT) + 3.0  # off-centre on purpose
    Y = torch.sin(X[:, :D]) + 0.1 * torch.randn(n, D, generator=gen, dtype=DT)
    log_ell = (0.3 * torch.randn(D, E, generator=gen, dtype=DT)).requires_grad_(True)
    log_sf2 = (0.2 * torch.randn(D, generator=gen, dtype=DT)).requires_grad_(True)
    noise = (0.01 + 0.05 * torch.rand(D, generator=gen, dtype=DT)).requires_grad_(True)
    return X, Y, log_ell, log_sf2, noise


def _textbook(X, Y, log_ell, log_sf2, noise):
    """log N(y_a | 0, K_a) by explicit distances, slogdet and solve: an independent oracle."""
    out = []
    n = X.shape[0]
    for a in range(Y.shape[1]):
        d = (X[:, None, :] - X[None, :, :]) / log_ell[a].exp()
        K = log_sf2[a].exp() * torch.exp(-0.5 * d.square().sum(-1))
        K = K + noise[a] * torch.eye(n, dtype=X.dtype)
        y = Y[:, a]
        out.append(
            -0.5 * y @ torch.linalg.solve(K, y)
            - 0.5 * torch.linalg.slogdet(K)[1]
            - 0.5 * n * math.log(2 * math.pi)
        )
    return torch.stack(out)


def test_value_and_gradient_match_the_textbook_formula():
    X, Y, log_ell, log_sf2, noise = _problem(n=40, E=4, D=3)
    params = [log_ell, log_sf2, noise]
    weights = torch.tensor([1.0, -0.5, 2.0], dtype=DT)  # an arbitrary incoming gradient
    got = se_log_evidence(X, Y, *params)
    want = _textbook(X, Y, *params)
    torch.testing.assert_close(got, want, rtol=1e-11, atol=1e-11)
    g_got = torch.autograd.grad((got * weights).sum(), params)
    g_want = torch.autograd.grad((want * weights).sum(), params)
    for a, b in zip(g_got, g_want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


def test_gradcheck_in_float64():
    X, Y, log_ell, log_sf2, noise = _problem(n=7, E=2, D=2, seed=3)
    assert torch.autograd.gradcheck(
        lambda a, b, c: se_log_evidence(X, Y, a, b, c), (log_ell, log_sf2, noise)
    )


def _composed_jittered(X, Y, log_ell, log_sf2, noise):
    """The evidence composed of torch operations around ``jittered_cholesky`` (autograd then
    differentiates the jitter's scale too): the oracle for the jittered case."""
    from safe_pilco.linalg import jittered_cholesky

    d = (X[:, None, :] - X[None, :, :]) / log_ell.exp()[:, None, None, :]
    K = log_sf2.exp()[:, None, None] * torch.exp(-0.5 * d.square().sum(-1))
    K = K + noise[:, None, None] * torch.eye(X.shape[0], dtype=X.dtype)
    chol, _ = jittered_cholesky(K, name="oracle")
    alpha = torch.cholesky_solve(Y.T[..., None], chol).squeeze(-1)
    log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return -0.5 * (Y.T * alpha).sum(-1) - log_det - 0.5 * X.shape[0] * math.log(2 * math.pi)


def test_jittered_factorisation_differentiates_the_jittered_matrix():
    """Duplicate inputs and a tiny noise make K singular in float64: the jittered Cholesky
    factorises K + c·mean(diag K)·I, and the gradient is that matrix's, the jitter's
    dependence on the diagonal included."""
    X, Y, log_ell, log_sf2, _ = _problem(n=6, E=2, D=2, seed=1)
    X, Y = torch.cat([X, X[:3]]), torch.cat([Y, Y[:3]])
    noise = torch.tensor([1e-20, 1e-3], dtype=DT, requires_grad=True)
    params = [log_ell, log_sf2, noise]
    with pytest.warns(RuntimeWarning, match="test matrix: Cholesky needed a diagonal jitter"):
        value = se_log_evidence(X, Y, *params, name="test matrix")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        want = _composed_jittered(X, Y, *params)
    torch.testing.assert_close(value, want, rtol=1e-7, atol=1e-9)  # K is near singular
    for got, ref in zip(
        torch.autograd.grad(value.sum(), params),
        torch.autograd.grad(want.sum(), params),
        strict=True,
    ):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


def test_gradients_with_respect_to_the_data_are_refused():
    X, Y, log_ell, log_sf2, noise = _problem()
    X = X.requires_grad_(True)
    value = se_log_evidence(X, Y, log_ell, log_sf2, noise)
    with pytest.raises(RuntimeError, match="with respect to X and Y are not implemented"):
        value.sum().backward()


def test_float32_follows_the_inputs():
    X, Y, log_ell, log_sf2, noise = _problem(n=20)
    args = [t.detach().float() for t in (X, Y, log_ell, log_sf2, noise)]
    for t in args[2:]:
        t.requires_grad_(True)
    value = se_log_evidence(*args)
    assert value.dtype == torch.float32
    grads = torch.autograd.grad(value.sum(), args[2:])
    assert all(g.dtype == torch.float32 for g in grads)
    want = se_log_evidence(X, Y, log_ell, log_sf2, noise)
    torch.testing.assert_close(value.double(), want.detach(), rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------------------------ FITC
def _sparse(n: int = 40, M: int = 8, seed: int = 0, jitter: float = 1e-8):
    from safe_pilco.models.sparse import SparseMGPR

    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(n, 3, generator=gen, dtype=DT) + 1.5
    Y = torch.sin(X[:, :2]) + 0.05 * torch.randn(n, 2, generator=gen, dtype=DT)
    model = SparseMGPR(X, Y, num_inducing=M, jitter=jitter, seed=seed)
    params = [p.detach().clone() for p in model._raw_parameters()]
    params[0] += 0.3 * torch.randn(params[0].shape, generator=gen, dtype=DT)
    params[3] += 0.2 * torch.randn(params[3].shape, generator=gen, dtype=DT)  # Z off the data
    return model, [p.requires_grad_(True) for p in params]


def _dense_fitc(model, log_ell, log_sf2, raw_noise, Z):
    """log N(y_a | 0, Q_a + Λ_a) with the n x n covariance formed explicitly: the oracle."""
    X, Y = model.X, model.Y
    out = []
    for a in range(Y.shape[1]):
        ell, sf2 = log_ell[a].exp(), log_sf2[a].exp()

        def k(p, q, ell=ell, sf2=sf2):
            d = (p[:, None, :] - q[None, :, :]) / ell
            return sf2 * torch.exp(-0.5 * d.square().sum(-1))

        k_zz = k(Z, Z) + model.jitter * sf2 * torch.eye(Z.shape[0], dtype=DT)
        k_zx = k(Z, X)
        Q = k_zx.T @ torch.linalg.solve(k_zz, k_zx)
        lam = (sf2 - Q.diagonal()).clamp_min(0.0) + model.noise_floor + raw_noise[a].exp()
        C = Q + torch.diag(lam)
        y = Y[:, a]
        out.append(
            -0.5 * y @ torch.linalg.solve(C, y)
            - 0.5 * torch.linalg.slogdet(C)[1]
            - 0.5 * X.shape[0] * math.log(2 * math.pi)
        )
    return torch.stack(out)


@pytest.mark.parametrize("inducing", ["moved", "training rows"])
def test_fitc_value_and_gradient_match_autograd_and_the_dense_formula(inducing):
    """Against autograd through the composed Woodbury form and through the explicit n x n
    covariance. With inducing inputs on training rows and no jitter, ``σ²_f - Q_ii`` is zero
    there up to round-off (the clamp cuts 5 of those 16 entries to 0; their derivative is zero
    either way, since ``σ²_f - Q_ii ≡ 0`` at an inducing input)."""
    model, params = _sparse(jitter=0.0 if inducing == "training rows" else 1e-8)
    if inducing == "training rows":
        with torch.no_grad():
            params[3].copy_(model.X[:8])
    weights = torch.tensor([1.0, -0.7], dtype=DT)
    got = model._log_evidence(*params)
    for ref_fn, rtol in ((model._composed_log_evidence, 1e-10), (_dense_fitc, 1e-6)):
        ref = ref_fn(*params) if ref_fn is not _dense_fitc else _dense_fitc(model, *params)
        torch.testing.assert_close(got, ref, rtol=rtol, atol=rtol)
        g_got = torch.autograd.grad((got * weights).sum(), params, retain_graph=True)
        g_ref = torch.autograd.grad((ref * weights).sum(), params)
        for name, a, b in zip(["log ℓ", "log σ²_f", "noise", "Z"], g_got, g_ref, strict=True):
            scale = float(b.abs().max())
            torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * scale, msg=name)


def test_fitc_gradcheck_in_float64():
    model, params = _sparse(n=9, M=3, seed=2)
    assert torch.autograd.gradcheck(lambda *p: model._log_evidence(*p), tuple(params))


def test_fitc_with_a_singular_inducing_kernel_takes_the_composed_jittered_path():
    """Duplicate inducing inputs without jitter: K_ZZ is singular, the jittered fallback of the
    composed evidence factorises it (and warns), and autograd differentiates that path."""
    model, params = _sparse(jitter=0.0)
    with torch.no_grad():
        params[3][1].copy_(params[3][0])
    with pytest.warns(RuntimeWarning, match="K_ZZ: Cholesky needed a diagonal jitter"):
        got = model._log_evidence(*params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = model._composed_log_evidence(*params)
        g_got = torch.autograd.grad(got.sum(), params)
        g_ref = torch.autograd.grad(ref.sum(), params)
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    for a, b in zip(g_got, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_fitc_gradients_with_respect_to_the_data_are_refused():
    from safe_pilco.models.evidence import fitc_log_evidence

    model, params = _sparse()
    X = model.X.detach().clone().requires_grad_(True)
    noise = model.noise_floor + params[2].exp()
    value = fitc_log_evidence(X, model.Y, params[3], params[0], params[1], noise, 1e-8, None)
    with pytest.raises(RuntimeError, match="with respect to X and Y are not implemented"):
        value.sum().backward()


def test_leading_dims_batch_several_settings_exactly():
    """Hyperparameters with a leading dim (e.g. restarts) give what each setting gives alone."""
    X, Y, _, _, _ = _problem(n=25, E=3, D=2, seed=5)
    gen = torch.Generator().manual_seed(6)
    log_ell = (0.3 * torch.randn(4, 2, 3, generator=gen, dtype=DT)).requires_grad_(True)
    log_sf2 = (0.2 * torch.randn(4, 2, generator=gen, dtype=DT)).requires_grad_(True)
    noise = (0.05 + 0.1 * torch.rand(4, 2, generator=gen, dtype=DT)).requires_grad_(True)
    weights = torch.randn(4, 2, generator=gen, dtype=DT)
    value = se_log_evidence(X, Y, log_ell, log_sf2, noise)
    assert value.shape == (4, 2)
    grads = torch.autograd.grad((value * weights).sum(), [log_ell, log_sf2, noise])
    for r in range(4):
        alone = se_log_evidence(X, Y, log_ell[r], log_sf2[r], noise[r])
        torch.testing.assert_close(value[r], alone, rtol=1e-13, atol=1e-13)
        own = torch.autograd.grad((alone * weights[r]).sum(), [log_ell, log_sf2, noise])
        for g, o in zip(grads, own, strict=True):
            torch.testing.assert_close(g[r], o[r], rtol=1e-12, atol=1e-13)


def test_bad_shapes_are_named():
    X, Y, log_ell, log_sf2, noise = _problem(n=10, E=3, D=2)
    cases = [
        ((X[:, 0], Y, log_ell, log_sf2, noise), r"X: expected shape \(n, E\), got \(10,\)"),
        ((X, Y[:9], log_ell, log_sf2, noise), r"Y: expected shape \(n = 10, D\).*got \(9, 2\)"),
        ((X, Y, log_ell[:, :2], log_sf2, noise), r"log_lengthscales: expected shape"),
        ((X, Y, log_ell, log_sf2[:1], noise), r"log_signal_variance: expected shape \(2\)"),
        (
            (X, Y, log_ell, log_sf2, noise[None]),
            r"noise_variance: expected shape \(2\), got \(1, 2\)",
        ),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            se_log_evidence(*args)
    from safe_pilco.models.evidence import fitc_log_evidence

    with pytest.raises(ValueError, match=r"Z: expected shape \(M, E = 3\).*got \(4, 2\)"):
        fitc_log_evidence(X, Y, X[:4, :2], log_ell, log_sf2, noise, 1e-8, None)
    with pytest.raises(ValueError, match=r"log_lengthscales: expected shape \(D, E\) \(one"):
        fitc_log_evidence(X, Y, X[:4], log_ell[None], log_sf2, noise, 1e-8, None)
