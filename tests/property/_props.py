"""Strategies and invariant checks shared by the property-based tests.

(The test folders are not packages; pytest puts this folder on ``sys.path``, so the test modules
import this file as ``_props``.)

Random inputs come from a hypothesis-drawn seed plus a few drawn categorical choices (kind of
covariance, scale, batch shape, where to put a NaN), so cases are cheap to generate and shrink
towards simple ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from hypothesis import strategies as st

from safe_pilco.errors import NumericalError

DT = torch.float64

#: Covariance kinds: the first group is valid (PSD), the second must be rejected.
VALID_COVS = ("spd", "near_singular", "singular", "zero", "diagonal")
INVALID_COVS = ("indefinite", "asymmetric", "nan", "inf")
SCALES = (1e-6, 1e-3, 1.0, 1e3, 1e6)
BATCHES = ((), (1,), (3,), (2, 2))


def make_cov(rng: np.random.Generator, batch: tuple[int, ...], dim: int, kind: str, scale: float):
    """A ``(*batch, dim, dim)`` float64 covariance of the given kind, entries of order ``scale``."""
    A = rng.standard_normal((*batch, dim, dim))
    if kind == "spd":
        C = A @ np.swapaxes(A, -1, -2) / dim + 0.1 * np.eye(dim)
    elif kind == "near_singular":
        v = rng.standard_normal((*batch, dim, 1))
        C = v @ np.swapaxes(v, -1, -2) + 1e-12 * np.eye(dim)
    elif kind == "singular":
        v = rng.standard_normal((*batch, dim, 1))
        C = v @ np.swapaxes(v, -1, -2)
    elif kind == "zero":
        C = np.zeros((*batch, dim, dim))
    elif kind == "diagonal":
        C = np.zeros((*batch, dim, dim)) + np.diag(rng.uniform(0.0, 2.0, dim))
    elif kind == "indefinite":  # one eigenvalue in [-1, -0.1], the others in [0.1, 2]
        Q, _ = np.linalg.qr(A)
        eig = rng.uniform(0.1, 2.0, (*batch, dim))
        eig[..., 0] = -rng.uniform(0.1, 1.0, batch)
        C = (Q * eig[..., None, :]) @ np.swapaxes(Q, -1, -2)
    elif kind == "asymmetric":
        C = A @ np.swapaxes(A, -1, -2) / dim + np.eye(dim)
        C[..., 0, -1] += 1.0 if dim > 1 else 0.0
        if dim == 1:
            C = -C  # a negative variance: the 1-D way to be invalid
    elif kind in ("nan", "inf"):
        C = A @ np.swapaxes(A, -1, -2) / dim + np.eye(dim)
        idx = tuple(int(rng.integers(0, s)) for s in C.shape)
        C[idx] = math.nan if kind == "nan" else math.inf
    else:  # pragma: no cover
        raise AssertionError(kind)
    return torch.as_tensor(scale * C, dtype=DT)


def make_mean(rng: np.random.Generator, batch: tuple[int, ...], dim: int, scale: float, bad: str):
    m = rng.standard_normal((*batch, dim)) * scale
    if bad in ("nan", "inf"):
        idx = tuple(int(rng.integers(0, s)) for s in m.shape)
        m[idx] = math.nan if bad == "nan" else -math.inf
    return torch.as_tensor(m, dtype=DT)


@dataclass
class GaussianCase:
    mean: torch.Tensor
    cov: torch.Tensor
    valid: bool
    description: str


@st.composite
def gaussians(draw, dim: int | None = None, max_dim: int = 3, allow_invalid: bool = True):
    """A batch of Gaussians, valid or (with ``allow_invalid``) invalid in one declared way."""
    seed = draw(st.integers(0, 2**32 - 1))
    D = dim if dim is not None else draw(st.integers(1, max_dim))
    batch = draw(st.sampled_from(BATCHES))
    scale = draw(st.sampled_from(SCALES))
    mean_scale = draw(st.sampled_from((0.0, *SCALES)))
    kinds = VALID_COVS + (INVALID_COVS if allow_invalid else ())
    kind = draw(st.sampled_from(kinds))
    bad_mean = draw(st.sampled_from(("ok", "ok", "ok", "nan", "inf"))) if allow_invalid else "ok"
    rng = np.random.default_rng(seed)
    cov = make_cov(rng, batch, D, kind, scale)
    mean = make_mean(rng, batch, D, mean_scale, bad_mean)
    valid = kind in VALID_COVS and bad_mean == "ok"
    return GaussianCase(
        mean, cov, valid, f"D={D} batch={batch} cov={kind}@{scale:g} mean={bad_mean}@{mean_scale:g}"
    )


def assert_named_error(exc: BaseException, names: tuple[str, ...]) -> None:
    """The library's documented failure: ValueError or NumericalError naming an argument."""
    assert isinstance(exc, ValueError | NumericalError), f"undocumented {type(exc).__name__}: {exc}"
    text = str(exc)
    assert any(n in text for n in names), f"message names none of {names}: {text}"


def assert_finite(*tensors: torch.Tensor) -> None:
    for t in tensors:
        t = t.detach()
        assert bool(torch.isfinite(t).all()), f"non-finite result of shape {tuple(t.shape)}: {t}"


def assert_psd(cov: torch.Tensor, *, rtol: float = 1e-8, atol: float = 0.0) -> None:
    """Symmetric to round-off and eigenvalues >= -rtol * max|eig| - atol."""
    cov = cov.detach()
    assert_finite(cov)
    scale = cov.abs().amax(dim=(-2, -1), keepdim=True).clamp_min(1e-300)
    asym = (cov - cov.transpose(-1, -2)).abs() / scale
    assert float(asym.max()) <= 1e-10, f"asymmetric covariance (relative {float(asym.max()):.3g})"
    eig = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(-1, -2)))
    big = eig.abs().amax(-1).clamp_min(1e-300)
    worst = float((eig[..., 0] / big).min()) if cov.shape[-1] else 0.0
    assert bool((eig[..., 0] >= -rtol * big - atol).all()), (
        f"not PSD: min eig / max|eig| = {worst:.3g}"
    )


def assert_probability(p: torch.Tensor) -> None:
    p = p.detach()
    assert_finite(p)
    assert bool(((p >= 0.0) & (p <= 1.0)).all()), f"probability outside [0, 1]: {p}"
