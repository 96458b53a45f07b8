"""Tests of the fused C++ CPU kernel of ``exp_bilinear_sum`` against the pure-torch reference.

The kernel is built once per test session (the first build takes about two minutes); the tests of
the kernel itself are skipped, with the reason, only where it cannot be built at all.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from types import ModuleType

import pytest
import torch

import safe_pilco.moments.se as se
from safe_pilco import settings
from safe_pilco.moments import fused
from safe_pilco.moments.se import SETerms, exp_bilinear_sum, se_moment_match

DT = torch.float64
NEEDS = ("need_u", "need_v", "need_s", "need_ba", "need_bb")
OUTPUTS = ("y", "jac_u", "jac_v", "col_sum", "jac_ba", "q_t_beta_a")


@pytest.fixture(scope="module")
def kernel(fused_kernel) -> ModuleType:
    """The compiled kernel (see the ``fused_kernel`` fixture of conftest.py)."""
    return fused_kernel


#: The row passes of the kernel: the build's own ("default": AVX2 or baseline) and AVX-512.
ISAS = ["default", "avx512"]


def _cpu_has_avx512() -> bool:
    """torch's own CPU detection (independent of the kernel's)."""
    return torch.backends.cpu.get_cpu_capability() == "AVX512"


def _build_isa() -> str:
    """The row pass the build's own flags give (what ``default`` selects)."""
    return "avx2" if "-mavx2" in fused.compile_flags() else "baseline"


@pytest.fixture(params=ISAS)
def row_isa(request, kernel) -> Iterator[str]:
    """Run the test with each row pass of the kernel (AVX-512 where the CPU has it)."""
    if request.param == "avx512" and not _cpu_has_avx512():
        pytest.skip("this CPU has no AVX-512")
    in_use = fused.set_kernel_isa(request.param)
    try:
        yield in_use
    finally:
        fused.set_kernel_isa("auto")


def _path(use_fused: bool) -> AbstractContextManager[str]:
    """The fused path of ``exp_bilinear_sum`` where the kernel is available (``True``: the
    setting ``"auto"``) or the pure-torch one (``False``: ``"torch"``)."""
    return settings.kernel("auto" if use_fused else "torch")


@contextmanager
def _threads(num: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(num)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _inputs(
    L: int, P: int, n: int, m: int, k: int, pd: int, m_kind: str | None, dtype=DT, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """Flattened ``U, V, s, β_a, β_b`` and ``M`` (``(Pd, n, m)``, ``(L, Pd, n, m)`` or ``None``)."""
    gen = torch.Generator().manual_seed(seed)
    scale = 1.0 / k**0.5
    U = scale * torch.randn(L, P, n, k, generator=gen, dtype=dtype)
    V = scale * torch.randn(L, P, m, k, generator=gen, dtype=dtype)
    s = 0.5 * torch.randn(L, P, m, generator=gen, dtype=dtype)
    beta_a = torch.randn(L, P, n, generator=gen, dtype=dtype)
    beta_b = torch.randn(L, P, m, generator=gen, dtype=dtype)
    M = None
    if pd and m_kind == "3d":
        M = torch.randn(pd, n, m, generator=gen, dtype=dtype)
    elif pd and m_kind == "4d":
        M = torch.randn(L, pd, n, m, generator=gen, dtype=dtype)
    return U, V, s, beta_a, beta_b, M


def _assert_close(got: torch.Tensor, want: torch.Tensor, dtype=DT, name: str = "") -> None:
    """float64: 1e-12 relative, 1e-14 absolute on the tensor's scale; float32 looser."""
    scale = max(1.0, float(want.abs().max())) if want.numel() else 1.0
    rtol, atol = (1e-12, 1e-14 * scale) if dtype == torch.float64 else (2e-5, 2e-6 * scale)
    torch.testing.assert_close(got, want, rtol=rtol, atol=atol, msg=lambda m: f"{name}: {m}")


# (L, P, n, m, k, Pd, kind of M): n != m; m > 128 and n > 8 exercise the column chunks and row
# blocks; k = 13 the generic (not unrolled) path; the last two are large enough (>= ~32k entries
# of Q per thread) to be split between threads, one with a single pair cut in three.
SHAPES = [
    (1, 1, 7, 5, 3, 0, None),
    (1, 3, 20, 33, 6, 1, "3d"),
    (3, 3, 17, 9, 6, 1, "4d"),
    (1, 10, 40, 31, 6, 4, "3d"),
    (3, 10, 13, 140, 3, 4, "4d"),
    (3, 1, 150, 261, 6, 1, "3d"),
    (1, 3, 25, 19, 13, 3, "4d"),
    (3, 3, 9, 300, 7, 3, "3d"),
    (1, 1, 400, 300, 6, 1, "3d"),
    (2, 3, 100, 200, 6, 2, "4d"),
]
SHAPE_IDS = ["L{}-P{}-n{}-m{}-k{}-Pd{}-{}".format(*shape) for shape in SHAPES]


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("shape", SHAPES, ids=SHAPE_IDS)
def test_forward_outputs_match_torch_path(kernel, row_isa, shape, threads):
    U, V, s, ba, bb, M = _inputs(*shape)
    for needs in [(True,) * 5, (True, False, True, False, False), (False,) * 5]:
        want = se._exp_bilinear_forward_torch(U, V, s, ba, bb, M, *needs)
        with _threads(threads):
            got = fused.exp_bilinear_forward(U, V, s, ba, bb, M, *needs)
        for name, g, w in zip(OUTPUTS, got, want, strict=True):
            assert (g is None) == (w is None), name
            if w is not None:
                assert g.shape == w.shape and g.dtype == w.dtype, name
                _assert_close(g, w, name=f"{name} {needs}")


@pytest.mark.parametrize("shape", SHAPES[1:6], ids=SHAPE_IDS[1:6])
def test_forward_outputs_match_torch_path_float32(kernel, row_isa, shape):
    U, V, s, ba, bb, M = _inputs(*shape, dtype=torch.float32)
    want = se._exp_bilinear_forward_torch(U, V, s, ba, bb, M, *(True,) * 5)
    got = fused.exp_bilinear_forward(U, V, s, ba, bb, M, *(True,) * 5)
    for name, g, w in zip(OUTPUTS, got, want, strict=True):
        assert g.dtype == torch.float32, name
        _assert_close(g, w, dtype=torch.float32, name=name)


def _symmetric_inputs(
    L: int, P: int, n: int, k: int, psym: int, pd: int, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """``_inputs`` whose pairs ``p < psym`` have a symmetric ``G``: ``U[i] = [z_i C, h_i]``,
    ``V[j] = [z_j, 1]``, ``s = h`` (so ``U[i]·V[j] + s[j] = z_i C z_j + h_i + h_j``, ``C``
    symmetric), ``β_b = β_a`` and ``M`` symmetrised."""
    U, V, s, ba, bb, M = _inputs(L, P, n, n, k, pd, "3d" if pd else None, seed=seed)
    gen = torch.Generator().manual_seed(seed + 100)
    z = torch.randn(L, psym, n, k - 1, generator=gen, dtype=DT) / k**0.5
    C = torch.randn(L, psym, k - 1, k - 1, generator=gen, dtype=DT) / k**0.5
    C = 0.5 * (C + C.transpose(-1, -2))
    h = 0.5 * torch.randn(L, psym, n, generator=gen, dtype=DT)
    U[:, :psym] = torch.cat([z @ C, h.unsqueeze(-1)], dim=-1)
    V[:, :psym] = torch.cat([z, torch.ones_like(h).unsqueeze(-1)], dim=-1)
    s[:, :psym] = h
    bb[:, :psym] = ba[:, :psym]
    if M is not None:
        M = 0.5 * (M + M.transpose(-1, -2))
    return U, V, s, ba, bb, M


# (L, P, n, k, psym, Pd): fewer rows than a row block, several blocks and column chunks, the
# generic k, all pairs symmetric or some, with and without M, split between threads.
SYM_SHAPES = [
    (1, 1, 5, 3, 1, 0),
    (1, 3, 20, 6, 1, 1),
    (3, 10, 37, 6, 4, 4),
    (2, 3, 140, 6, 3, 2),
    (1, 4, 150, 13, 2, 2),
    (1, 3, 300, 6, 2, 3),
    (2, 1, 400, 6, 1, 1),
]


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize(
    "shape", SYM_SHAPES, ids=["L{}-P{}-n{}-k{}-sym{}-Pd{}".format(*s) for s in SYM_SHAPES]
)
def test_symmetric_pairs_match_torch_path(kernel, row_isa, shape, threads):
    """``sym_pairs``: half the (n, n) sweep of the symmetric pairs gives the full sweep's y,
    ∂y/∂U and ∂y/∂s (against the pure-torch path, which knows nothing of the symmetry)."""
    L, P, n, k, psym, pd = shape
    U, V, s, ba, bb, M = _symmetric_inputs(L, P, n, k, psym, pd)
    for needs in [
        (True, False, True, False, False),
        (True, False, False, False, False),
        (False,) * 5,
    ]:
        want = se._exp_bilinear_forward_torch(U, V, s, ba, bb, M, *needs)
        with _threads(threads):
            got = fused.exp_bilinear_forward(U, V, s, ba, bb, M, *needs, sym_pairs=psym)
        for name, g, w in zip(OUTPUTS, got, want, strict=True):
            assert (g is None) == (w is None), name
            if w is not None:
                _assert_close(g, w, name=f"{name} {needs}")


def test_symmetric_pairs_use_half_the_sweep(kernel):
    """On inputs that are not symmetric the half sweep differs from the full one (so the tests
    above do exercise it), and it leaves the pairs from sym_pairs on as they were."""
    U, V, s, ba, bb, M = _inputs(1, 2, 50, 50, 4, 1, "3d")
    full = fused.exp_bilinear_forward(U, V, s, ba, bb, M, True, False, True, False, False)
    half = fused.exp_bilinear_forward(
        U, V, s, ba, bb, M, True, False, True, False, False, sym_pairs=1
    )
    for g, w in zip(half[:4:3] + half[1:2], full[:4:3] + full[1:2], strict=True):
        assert not torch.allclose(g[:, 0], w[:, 0])
        torch.testing.assert_close(g[:, 1], w[:, 1], rtol=1e-13, atol=0)


def test_symmetric_pairs_bad_requests(kernel):
    U, V, s, ba, bb, M = _inputs(1, 2, 6, 5, 3, 1, "3d")
    with pytest.raises(ValueError, match="sym_pairs must be in"):
        fused.exp_bilinear_forward(U, V, s, ba, bb, M, True, False, True, False, False, 3)
    with pytest.raises(ValueError, match=r"m == n.*got n = 6, m = 5"):
        fused.exp_bilinear_forward(U, V, s, ba, bb, M, True, False, True, False, False, 1)
    U, V, s, ba, bb, M = _inputs(1, 2, 6, 6, 3, 1, "3d")
    with pytest.raises(ValueError, match="need_v"):
        fused.exp_bilinear_forward(U, V, s, ba, bb, M, True, True, True, False, False, 1)


def _value_and_grads(args, M, grad_y, use_fused: bool) -> list[torch.Tensor]:
    """``y`` and the gradients of ``Σ grad_y ∘ y`` w.r.t. the inputs that require one."""
    leaves = [a.detach().clone().requires_grad_(a.requires_grad) for a in args]
    with _path(use_fused):
        y = exp_bilinear_sum(*leaves, M)
    wrt = [a for a in leaves if a.requires_grad]
    grads = torch.autograd.grad((y * grad_y).sum(), wrt)
    return [y.detach(), *grads]


@pytest.mark.parametrize("v_grad", [False, True], ids=["V-const", "V-grad"])
@pytest.mark.parametrize("beta_grad", [False, True], ids=["beta-const", "beta-grad"])
@pytest.mark.parametrize("shape", SHAPES[1:5], ids=SHAPE_IDS[1:5])
def test_gradients_match_torch_path(kernel, row_isa, shape, v_grad, beta_grad):
    U, V, s, ba, bb, M = _inputs(*shape, seed=1)
    U.requires_grad_()
    s.requires_grad_()
    V.requires_grad_(v_grad)
    ba.requires_grad_(beta_grad)
    bb.requires_grad_(beta_grad)
    grad_y = torch.randn(U.shape[:2], generator=torch.Generator().manual_seed(2), dtype=DT)
    want = _value_and_grads((U, V, s, ba, bb), M, grad_y, use_fused=False)
    got = _value_and_grads((U, V, s, ba, bb), M, grad_y, use_fused=True)
    assert len(got) == len(want) == 3 + int(v_grad) + 2 * int(beta_grad)
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        _assert_close(g, w, name=f"output {i}")


def test_broadcast_leading_dims_and_expanded_M(kernel):
    """``exp_bilinear_sum``'s broadcasting and a 4-D ``M`` that is a stride-0 expansion."""
    gen = torch.Generator().manual_seed(3)
    P, n, m, k, pd = 3, 11, 14, 5, 2
    U = torch.randn(3, P, n, k, generator=gen, dtype=DT).mul_(0.4).requires_grad_()
    V = torch.randn(P, m, k, generator=gen, dtype=DT).mul_(0.4).requires_grad_()
    s = torch.randn(2, 1, P, m, generator=gen, dtype=DT).requires_grad_()
    ba = torch.randn(3, P, n, generator=gen, dtype=DT)
    bb = torch.randn(2, 3, P, m, generator=gen, dtype=DT)
    M = torch.randn(pd, n, m, generator=gen, dtype=DT).expand(2, 3, pd, n, m)
    grad_y = torch.randn(2, 3, P, generator=gen, dtype=DT)
    want = _value_and_grads((U, V, s, ba, bb), M, grad_y, use_fused=False)
    got = _value_and_grads((U, V, s, ba, bb), M, grad_y, use_fused=True)
    assert got[0].shape == (2, 3, P)
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        _assert_close(g, w, name=f"output {i}")


def test_gradcheck_fused_path(kernel):
    U, V, s, ba, bb, M = _inputs(2, 3, 6, 5, 3, 2, "4d", seed=4)
    args = [a.requires_grad_() for a in (U, V, s, ba, bb)]
    with _path(True):
        assert torch.autograd.gradcheck(lambda *a: exp_bilinear_sum(*a, M), args)
        assert torch.autograd.gradcheck(lambda *a: exp_bilinear_sum(*a), args)


def test_fused_path_is_used_and_switch_forces_torch(kernel, monkeypatch):
    U, V, s, ba, bb, M = _inputs(1, 3, 6, 5, 3, 1, "3d")
    calls = {"fused": 0, "torch": 0}
    fused_fn, torch_fn = fused.exp_bilinear_forward, se._exp_bilinear_forward_torch

    def count(key, fn):
        def wrapped(*args):
            calls[key] += 1
            return fn(*args)

        return wrapped

    monkeypatch.setattr(fused, "exp_bilinear_forward", count("fused", fused_fn))
    monkeypatch.setattr(se, "_exp_bilinear_forward_torch", count("torch", torch_fn))
    with _path(True):
        y_fused = exp_bilinear_sum(U, V, s, ba, bb, M)
    assert calls == {"fused": 1, "torch": 0}
    with _path(False):
        y_torch = exp_bilinear_sum(U, V, s, ba, bb, M)
    assert calls == {"fused": 1, "torch": 1}
    # Not handled by the kernel (mixed dtypes): the torch path, whatever the switch says.
    with _path(True):
        exp_bilinear_sum(U, V, s, ba, bb, M.float())
    assert calls == {"fused": 1, "torch": 2}
    _assert_close(y_fused, y_torch)


def test_extreme_exponents_underflow_and_overflow(kernel, row_isa):
    """Exponents far below -745 give exact zeros (and subnormals near it), as in torch."""
    U, V, s, ba, bb, M = _inputs(1, 2, 9, 7, 3, 1, "3d")
    s = s + torch.tensor([[0.0], [-744.0]], dtype=DT)  # pair 1: Q down to subnormals and 0
    s[0, 1, :3] = -2000.0
    want = se._exp_bilinear_forward_torch(U, V, s, ba, bb, M, *(True,) * 5)
    got = fused.exp_bilinear_forward(U, V, s, ba, bb, M, *(True,) * 5)
    for name, g, w in zip(OUTPUTS, got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-300, msg=lambda m, n=name: f"{n} {m}")
    s_big = s.clone()
    s_big[0, 0, 0] = 800.0  # exp overflows: inf (or nan from inf - inf) where torch has them too
    want = se._exp_bilinear_forward_torch(U, V, s_big, ba, bb, None, *(False,) * 5)[0]
    got = fused.exp_bilinear_forward(U, V, s_big, ba, bb, None, *(False,) * 5)[0]
    assert bool(torch.isfinite(got[0, 0])) == bool(torch.isfinite(want[0, 0])) is False
    _assert_close(got[0, 1], want[0, 1])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_elementwise_exp_accuracy(kernel, row_isa, dtype):
    """With ``n = 1``, ``U = V = 0`` and ``β_a = 1``, ``Qᵀβ_a`` is ``exp(s)`` element by element."""
    gen = torch.Generator().manual_seed(6)
    lo, hi = (-760.0, 720.0) if dtype == torch.float64 else (-110.0, 95.0)
    s = torch.cat(
        [
            torch.empty(4000, dtype=DT).uniform_(lo, hi, generator=gen),
            torch.empty(4000, dtype=DT).uniform_(-5.0, 5.0, generator=gen),
            torch.tensor([0.0, -0.0, 1e-300, -745.13, -745.14, 709.78, 709.79, 88.7, -103.9]),
            torch.tensor([float("inf"), -float("inf"), float("nan")]),
        ]
    ).to(dtype)
    m = s.numel()
    zeros = torch.zeros(1, 1, m, 2, dtype=dtype)
    out = fused.exp_bilinear_forward(
        zeros[:, :, :1],
        zeros,
        s.view(1, 1, m),
        torch.ones(1, 1, 1, dtype=dtype),
        torch.ones(1, 1, m, dtype=dtype),
        None,
        False,
        False,
        False,
        False,
        True,
    )[5].view(m)
    ref = torch.exp(s)  # decides which results are normal, subnormal, 0, inf or NaN
    want = torch.exp(s.double())
    tiny, eps = torch.finfo(dtype).tiny, torch.finfo(dtype).eps
    normal = torch.isfinite(ref) & (ref >= tiny)
    assert float(((out.double() - want) / want)[normal].abs().max()) <= 2 * eps
    sub = torch.isfinite(ref) & (ref < tiny)
    assert float((out.double() - want)[sub].abs().max()) <= tiny * eps
    other = ~torch.isfinite(ref)
    assert torch.equal(out[other].isnan(), ref[other].isnan())
    assert torch.equal(out[other & ~ref.isnan()], ref[other & ~ref.isnan()])


def test_empty_dimensions(kernel):
    for n, m in [(0, 4), (4, 0)]:
        U, V, s, ba, bb, M = _inputs(2, 3, n, m, 3, 1, "3d")
        want = se._exp_bilinear_forward_torch(U, V, s, ba, bb, M, *(True,) * 5)
        got = fused.exp_bilinear_forward(U, V, s, ba, bb, M, *(True,) * 5)
        for name, g, w in zip(OUTPUTS, got, want, strict=True):
            assert g.shape == w.shape, name
            assert bool((g == 0).all()) and bool((w == 0).all()), name


def test_se_moment_match_fused_matches_torch(kernel, row_isa):
    gen = torch.Generator().manual_seed(5)
    n, E, D = 40, 3, 3
    X = torch.randn(n, E, generator=gen, dtype=DT)
    inv_ell = (1.0 + torch.rand(D, E, generator=gen, dtype=DT)).reciprocal().requires_grad_()
    log_sf2 = (0.3 * torch.randn(D, generator=gen, dtype=DT)).requires_grad_()
    beta = torch.randn(D, n, generator=gen, dtype=DT).requires_grad_()
    A = torch.randn(D, n, n, generator=gen, dtype=DT)
    inv_k = A @ A.transpose(-1, -2) / n + torch.eye(n, dtype=DT)
    mean = (0.3 * torch.randn(2, E, generator=gen, dtype=DT)).requires_grad_()
    B = 0.3 * torch.randn(2, E, E, generator=gen, dtype=DT)
    cov = (B @ B.transpose(-1, -2)).requires_grad_()
    params = (inv_ell, log_sf2, beta, mean, cov)

    def run(use_fused: bool) -> list[torch.Tensor]:
        terms = SETerms(X, inv_ell, log_sf2, beta, inv_k)
        with _path(use_fused):
            outs = se_moment_match(mean, cov, terms)
        loss = sum(
            (o * torch.linspace(0.5, 1.5, o.numel(), dtype=DT).view_as(o)).sum() for o in outs
        )
        return [o.detach() for o in outs] + list(torch.autograd.grad(loss, params))

    for i, (g, w) in enumerate(zip(run(True), run(False), strict=True)):
        _assert_close(g, w, name=f"output {i}")


def test_build_failure_falls_back_with_one_warning(monkeypatch, caplog):
    def fail() -> ModuleType:
        raise RuntimeError("simulated compiler error")

    monkeypatch.setattr(fused, "_build", fail)
    monkeypatch.setattr(fused, "_missing_tool", lambda: None)
    monkeypatch.setattr(fused, "_loaded", False)
    monkeypatch.setattr(fused, "_module", None)
    monkeypatch.setattr(fused, "_reason", None)
    monkeypatch.setattr(fused, "_build_seconds", None)
    monkeypatch.delenv(fused.ENV_DISABLE, raising=False)
    U, V, s, ba, bb, M = _inputs(1, 3, 6, 5, 3, 1, "3d")
    with caplog.at_level(logging.WARNING, logger=fused.__name__), _path(True):
        y = exp_bilinear_sum(U, V, s, ba, bb, M)
        exp_bilinear_sum(U, V, s, ba, bb, M)
    assert not fused.fused_available()
    assert "simulated compiler error" in (fused.unavailable_reason() or "")
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "simulated compiler error" in warnings[0].getMessage()
    want = se._exp_bilinear_forward_torch(U, V, s, ba, bb, M, *(False,) * 5)[0]
    torch.testing.assert_close(y, want, rtol=0, atol=0)


def test_missing_ninja_falls_back(monkeypatch):
    from torch.utils import cpp_extension

    monkeypatch.setattr(cpp_extension, "is_ninja_available", lambda: False)
    monkeypatch.setattr(fused, "_loaded", False)
    monkeypatch.setattr(fused, "_module", None)
    monkeypatch.setattr(fused, "_reason", None)
    monkeypatch.delenv(fused.ENV_DISABLE, raising=False)
    assert fused.load_fused() is None
    assert "ninja" in (fused.unavailable_reason() or "")


def test_env_var_disables_fused_kernel_in_subprocess(tmp_path):
    script = textwrap.dedent(
        """
        import torch
        from safe_pilco.moments import fused
        from safe_pilco.moments.se import _exp_bilinear_forward_torch, exp_bilinear_sum
        g = torch.Generator().manual_seed(0)
        U = torch.randn(1, 2, 5, 3, generator=g, dtype=torch.float64)
        V = torch.randn(1, 2, 4, 3, generator=g, dtype=torch.float64)
        s = torch.randn(1, 2, 4, generator=g, dtype=torch.float64)
        ba = torch.randn(1, 2, 5, generator=g, dtype=torch.float64)
        bb = torch.randn(1, 2, 4, generator=g, dtype=torch.float64)
        y = exp_bilinear_sum(U, V, s, ba, bb)
        want = _exp_bilinear_forward_torch(U, V, s, ba, bb, None, *(False,) * 5)[0]
        assert torch.equal(y, want)
        assert fused.load_fused() is None and not fused.fused_available()
        print("REASON:", fused.unavailable_reason())
        """
    )
    env = {**os.environ, fused.ENV_DISABLE: "1", fused.ENV_BUILD_DIR: str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert f"REASON: disabled by {fused.ENV_DISABLE}" in done.stdout
    assert not any(tmp_path.iterdir())  # nothing was built


def test_is_built_tells_whether_loading_would_compile(kernel, tmp_path):
    """``is_built()`` is true once the kernel is loaded, and in a fresh process whose build folder
    holds this build; false for an empty build folder (where it builds nothing); true when the
    kernel is disabled."""
    assert fused.is_built()
    script = "from safe_pilco.moments import fused; print('BUILT:', fused.is_built())"

    def fresh(**env_changes: str) -> str:
        env = {k: v for k, v in os.environ.items() if k != fused.ENV_DISABLE}
        env.update(env_changes)
        done = subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 0, done.stderr
        return done.stdout

    assert "BUILT: True" in fresh()  # the build this test session loaded
    empty = tmp_path / "empty"
    assert "BUILT: False" in fresh(**{fused.ENV_BUILD_DIR: str(empty)})
    assert not any(p.is_file() for p in empty.rglob("*"))  # nothing was built there
    assert "BUILT: True" in fresh(**{fused.ENV_BUILD_DIR: str(empty), fused.ENV_DISABLE: "1"})


@pytest.mark.parametrize("outcome", ["cached", "built", "failed"])
def test_load_announced_says_when_it_compiles(monkeypatch, outcome):
    """Silent when the build is cached; otherwise it says that it builds, then how long that
    took or why the kernel is unavailable; it returns what ``load_fused`` returns."""
    module = object()
    monkeypatch.setattr(fused, "is_built", lambda: outcome == "cached")
    monkeypatch.setattr(fused, "load_fused", lambda: None if outcome == "failed" else module)
    monkeypatch.setattr(fused, "build_seconds", lambda: 151.6)
    monkeypatch.setattr(fused, "unavailable_reason", lambda: "C++ compiler 'c++' not found")
    said: list[str] = []
    got = fused.load_announced(said.append)
    assert got is (None if outcome == "failed" else module)
    if outcome == "cached":
        assert said == []
        return
    assert len(said) == 2 and said[0].startswith("building the fused C++ kernel (first use")
    assert (
        said[1]
        == {
            "built": "fused kernel built in 152 s",
            "failed": "fused kernel unavailable (C++ compiler 'c++' not found); using the pure-torch "
            "path",
        }[outcome]
    )


def test_kernel_isa_auto_follows_the_cpu_and_can_be_switched(kernel):
    """``auto`` takes AVX-512 exactly where torch detects it; ``default`` is the build's own
    pass; a bad request names the argument; both passes agree to rounding."""
    build_isa = _build_isa()
    try:
        assert fused.set_kernel_isa("auto") == ("avx512" if _cpu_has_avx512() else build_isa)
        assert fused.kernel_isa() == fused.set_kernel_isa("auto")
        assert fused.set_kernel_isa("default") == build_isa == fused.kernel_isa()
        with pytest.raises(ValueError, match="request: expected 'auto', 'default' or 'avx512'"):
            fused.set_kernel_isa("sse2")
        if not _cpu_has_avx512():
            with pytest.raises(ValueError, match="no AVX-512"):
                fused.set_kernel_isa("avx512")
            return
        U, V, s, ba, bb, M = _inputs(*SHAPES[-1])
        outs = {}
        for isa in ISAS:
            fused.set_kernel_isa(isa)
            outs[isa] = fused.exp_bilinear_forward(U, V, s, ba, bb, M, *(True,) * 5)
        for name, a, b in zip(OUTPUTS, outs["default"], outs["avx512"], strict=True):
            _assert_close(b, a, name=name)
            assert not torch.equal(a, b) or name == "y", f"{name}: the same pass ran twice?"
    finally:
        fused.set_kernel_isa("auto")


@pytest.mark.parametrize("value", ["default", "bogus"])
def test_env_var_chooses_the_row_pass_in_subprocess(kernel, value):
    """``SAFE_PILCO_KERNEL_ISA`` is applied when the kernel loads; a value it does not understand
    is reported once and ``auto`` kept (the kernel stays available)."""
    script = textwrap.dedent(
        """
        import logging
        logging.basicConfig(level=logging.WARNING)
        from safe_pilco.moments import fused
        assert fused.fused_available(), fused.unavailable_reason()
        print("ISA:", fused.kernel_isa())
        """
    )
    env = {**os.environ, fused.ENV_ISA: value}
    env.pop(fused.ENV_DISABLE, None)
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    build_isa = _build_isa()
    auto_isa = "avx512" if _cpu_has_avx512() else build_isa
    assert f"ISA: {build_isa if value == 'default' else auto_isa}" in done.stdout
    if value == "bogus":
        assert f"{fused.ENV_ISA}=bogus ignored" in done.stderr
    else:
        assert "ignored" not in done.stderr
