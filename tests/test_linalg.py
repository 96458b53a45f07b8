"""Tests of safe_pilco.linalg.jittered_cholesky."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from safe_pilco import NumericalError
from safe_pilco.linalg import jittered_cholesky

DT = torch.float64
pytestmark = pytest.mark.usefixtures("single_thread")


def test_positive_definite_needs_no_jitter():
    A = torch.tensor([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]], dtype=DT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        chol, jitter = jittered_cholesky(A)
    assert jitter == 0.0
    torch.testing.assert_close(chol, torch.linalg.cholesky(A), rtol=0, atol=0)
    assert torch.equal(chol, chol.tril())


@pytest.mark.parametrize("scale", [1.0, 1e6])
def test_singular_psd_factorises_with_a_warning_naming_the_jitter(scale):
    A = scale * torch.ones(3, 3, dtype=DT)  # rank one: the plain factorisation hits a zero pivot
    assert not bool((torch.linalg.cholesky_ex(A).info == 0).all())
    with pytest.warns(
        RuntimeWarning, match=r"kernel K: Cholesky needed a diagonal jitter of 1\.0e-10"
    ):
        chol, jitter = jittered_cholesky(A, name="kernel K")
    assert jitter == 1e-10
    # The jitter is relative to mean(diag) = scale.
    want = A + 1e-10 * scale * torch.eye(3, dtype=DT)
    torch.testing.assert_close(chol @ chol.T, want, rtol=1e-12, atol=1e-12 * scale)


def test_jitter_escalates_by_factors_of_ten():
    A = torch.diag(torch.tensor([1.0, 1.0, -5e-9], dtype=DT))  # needs jitter * 2/3 > 5e-9
    with pytest.warns(RuntimeWarning, match=r"jitter of 1\.0e-08"):
        chol, jitter = jittered_cholesky(A)
    assert jitter == pytest.approx(1e-8, rel=1e-12)
    torch.testing.assert_close(
        chol @ chol.T, A + jitter * (2.0 / 3.0) * torch.eye(3, dtype=DT), rtol=1e-12, atol=1e-15
    )
    with pytest.raises(NumericalError, match=r"matrix of shape \(3, 3\): Cholesky failed"):
        jittered_cholesky(A, max_tries=2)


def test_batched_input():
    good = torch.eye(2, dtype=DT)
    bad = torch.ones(2, 2, dtype=DT)
    with pytest.warns(RuntimeWarning, match="jitter"):
        chol, jitter = jittered_cholesky(torch.stack([good, bad]))
    assert chol.shape == (2, 2, 2) and jitter == 1e-10
    torch.testing.assert_close(
        chol[1] @ chol[1].T, bad + 1e-10 * torch.eye(2, dtype=DT), rtol=1e-12, atol=1e-14
    )


def test_indefinite_raises_numerical_error():
    A = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=DT)
    with pytest.raises(NumericalError, match=r"G of shape \(2, 2\): .*far from positive definite"):
        jittered_cholesky(A, name="G")


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nan_or_inf_raises_numerical_error(bad):
    A = torch.eye(3, dtype=DT)
    A[1, 2] = A[2, 1] = bad
    with pytest.raises(NumericalError, match="K: cannot factorise, it contains NaN/inf"):
        jittered_cholesky(A, name="K")


def test_numerical_error_is_a_runtime_error():
    assert issubclass(NumericalError, RuntimeError)
