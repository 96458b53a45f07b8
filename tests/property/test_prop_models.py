"""Properties of safe_pilco.models.MGPR on tiny, degenerate data sets.

Data: one point, duplicate inputs, constant targets, inputs and targets at scales 1e-6 and 1e6,
NaN/inf anywhere. Construction and fitting either succeed with finite, positive hyperparameters
(noise above its floor) or raise ValueError naming X/Y (bad data) or NumericalError; predictions
have finite means and non-negative variances; moment matching gives a valid joint Gaussian.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from _props import DT, assert_finite, assert_named_error, assert_psd, gaussians
from hypothesis import given
from hypothesis import strategies as st

from safe_pilco import MGPR
from safe_pilco.errors import NumericalError

SCALES = (1e-6, 1.0, 1e6)


@st.composite
def data_sets(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    n, E, D = draw(st.integers(1, 6)), draw(st.integers(1, 2)), draw(st.integers(1, 2))
    kind = draw(st.sampled_from(["random", "duplicates", "constant_y", "zero_x", "bad_x", "bad_y"]))
    xs, ys = draw(st.sampled_from(SCALES)), draw(st.sampled_from(SCALES))
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, E)) * xs
    Y = np.sin(X.sum(-1, keepdims=True) / xs) * ys + 0.1 * ys * rng.standard_normal((n, D))
    if kind == "duplicates":
        X[n // 2 :] = X[0]
    elif kind == "constant_y":
        Y[:] = ys * 0.5
    elif kind == "zero_x":
        X[:] = 0.0
    elif kind in ("bad_x", "bad_y"):
        A = X if kind == "bad_x" else Y
        A[rng.integers(0, n), rng.integers(0, A.shape[1])] = draw(
            st.sampled_from([math.nan, math.inf, -math.inf])
        )
    valid = kind not in ("bad_x", "bad_y")
    return torch.as_tensor(X, dtype=DT), torch.as_tensor(Y, dtype=DT), valid, kind


def _build(X, Y, valid, kind):
    try:
        model = MGPR(X, Y)
    except ValueError as exc:
        assert not valid, f"{kind}: valid data raised {exc!r}"
        assert_named_error(exc, ("X", "Y"))
        return None
    assert valid, f"{kind}: invalid data accepted"
    return model


def _check_model(model: MGPR) -> None:
    for hp in (model.lengthscales, model.signal_variance, model.noise_variance):
        assert_finite(hp)
        assert bool((hp > 0).all())
    assert bool((model.noise_variance >= model.noise_floor).all())
    with torch.no_grad():
        mean, var = model.predict(model.X)
    assert_finite(mean, var)
    assert bool((var >= 0).all())


@given(data=data_sets(), restarts=st.integers(1, 2), seed=st.integers(0, 100))
def test_fit_on_degenerate_data_is_finite_or_a_numerical_error(data, restarts, seed):
    model = _build(*data)
    if model is None:
        return
    try:
        result = model.fit(maxiter=3, restarts=restarts, seed=seed)
    except NumericalError as exc:
        assert "MGPR" in str(exc)
        return
    assert_finite(result.log_marginal_likelihood, result.lengthscales, result.noise_variance)
    _check_model(model)


@given(data=data_sets(), draw=st.data())
def test_predict_and_moment_match_on_degenerate_data(data, draw):
    X, Y, valid, kind = data
    case = draw.draw(gaussians(dim=X.shape[1]))
    model = _build(X, Y, valid, kind)
    if model is None:
        return
    _check_model(model)
    try:
        mean_f, cov_f, cross = model.moment_match(case.mean, case.cov)
    except NumericalError as exc:  # inputs ~1e9 lengthscales from the data: float64 gives up
        assert case.valid and "MGPR.moment_match" in str(exc) and "lengthscales" in str(exc)
        return
    except Exception as exc:  # the property is about which exceptions
        assert not case.valid, f"{case.description}: {exc!r}"
        assert_named_error(exc, ("mean", "cov"))
        return
    assert case.valid, f"{case.description}: invalid input accepted"
    assert_finite(mean_f, cov_f, cross)
    batch = torch.broadcast_shapes(case.mean.shape[:-1], case.cov.shape[:-2])
    E, D = X.shape[1], Y.shape[1]
    S = case.cov.expand(*batch, E, E)
    J = torch.cat([torch.cat([S, cross], -1), torch.cat([cross.transpose(-1, -2), cov_f], -1)], -2)
    s_x = S.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True).sqrt()
    s_x = torch.where(s_x > 0, s_x, torch.ones_like(s_x)).expand(*batch, E)
    s_f = model.signal_variance.detach().sqrt().expand(*batch, D)
    scale = torch.cat([s_x, s_f], -1)
    assert_psd(J / (scale[..., :, None] * scale[..., None, :]), rtol=1e-7, atol=1e-7)
