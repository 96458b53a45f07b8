"""The one switch of the fast path (issue 22): ``safe_pilco.settings.kernel``.

Where the value comes from (block, process-wide value, environment), that each operation reads
it at its one dispatch point (the rollout, a step, the SE moment matching, the ``(n, n)`` pass),
and that ``"fused"`` raises :class:`KernelUnavailable` where the kernel cannot be had while
``"auto"`` falls back. The kernel's own availability is faked where it matters, so these tests
need no compiler (the ones that run the real kernel use the ``fused_kernel`` fixture).
"""

from __future__ import annotations

import doctest
import os
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator

import pytest
import torch
from torch import Tensor

import safe_pilco.moments.fused_step as fused_step
from safe_pilco import MGPR, PILCO, RBFController, SaturatingCost, settings
from safe_pilco.errors import KernelUnavailable, SafePilcoError
from safe_pilco.moments import fused, se
from safe_pilco.moments.se import SETerms, exp_bilinear_sum, se_moment_match_factor

DT = torch.float64


@pytest.fixture(autouse=True)
def _clean(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """No kernel setting from the environment or from an earlier test."""
    monkeypatch.delenv(settings.ENV_KERNEL, raising=False)
    monkeypatch.delenv(settings.ENV_NO_FUSED, raising=False)
    before = settings.set_kernel(None)
    yield
    settings.set_kernel(before)


@pytest.fixture
def no_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernel cannot be built here (as on a machine without a compiler)."""
    monkeypatch.setattr(fused, "_loaded", True)
    monkeypatch.setattr(fused, "_module", None)
    monkeypatch.setattr(fused, "_reason", "C++ compiler 'c++' not found")


def test_the_module_docstring_example_runs() -> None:
    result = doctest.testmod(settings, verbose=False)
    assert result.attempted >= 8 and result.failed == 0


# ----------------------------------------------------------------- where the value comes from
def test_the_default_is_auto() -> None:
    assert settings.kernel() == "auto"
    assert settings.kernel_source() == "the default"


@pytest.mark.parametrize("value", ["auto", "fused", "torch", " Torch "])
def test_the_environment_variable_gives_the_default(
    monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv(settings.ENV_KERNEL, value)
    assert settings.kernel() == value.strip().lower()
    assert settings.kernel_source() == f"SAFE_PILCO_KERNEL={value.strip().lower()}"


@pytest.mark.parametrize("value", ["1", "true", "yes", "on"])
def test_the_older_no_fused_variable_means_torch(
    monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv(settings.ENV_NO_FUSED, value)
    assert settings.kernel() == "torch"
    assert settings.kernel_source() == "SAFE_PILCO_NO_FUSED"
    monkeypatch.setenv(settings.ENV_NO_FUSED, "0")
    assert settings.kernel() == "auto"


def test_the_new_variable_wins_over_the_older_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(settings.ENV_NO_FUSED, "1")
    monkeypatch.setenv(settings.ENV_KERNEL, "auto")
    assert settings.kernel() == "auto"


def test_a_bad_environment_value_is_an_error_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv(settings.ENV_KERNEL, "fastest")
    with pytest.raises(ValueError, match=r"^SAFE_PILCO_KERNEL: expected 'auto', 'fused' or"):
        settings.kernel()


def test_set_kernel_overrides_the_environment_and_returns_what_it_replaced(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv(settings.ENV_KERNEL, "fused")
    assert settings.set_kernel("torch") is None
    assert settings.kernel() == "torch"
    assert settings.kernel_source() == "safe_pilco.settings.set_kernel('torch')"
    assert settings.set_kernel("auto") == "torch"
    assert settings.set_kernel(None) == "auto"
    assert settings.kernel() == "fused"  # the environment's again


def test_blocks_nest_override_the_process_value_and_restore_on_errors() -> None:
    settings.set_kernel("fused")
    with settings.kernel("torch") as inside:
        assert inside == "torch" == settings.kernel()
        assert settings.kernel_source() == "safe_pilco.settings.kernel('torch')"
        with settings.kernel("auto"):
            assert settings.kernel() == "auto"
        assert settings.kernel() == "torch"
        with pytest.raises(RuntimeError, match="boom"), settings.kernel("auto"):
            raise RuntimeError("boom")
        assert settings.kernel() == "torch"
    assert settings.kernel() == "fused"


@pytest.mark.parametrize("bad", ["fast", "", "TORCH", 1])
def test_bad_names_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^kernel: expected 'auto', 'fused' or 'torch', got"):
        settings.set_kernel(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^kernel: expected"):
        settings.kernel(bad)  # type: ignore[arg-type]


def test_a_block_belongs_to_its_thread_and_the_process_value_to_all() -> None:
    seen: dict[str, str] = {}

    def other() -> None:
        seen["other"] = settings.kernel()

    with settings.kernel("torch"):
        thread = threading.Thread(target=other)
        thread.start()
        thread.join()
    assert seen["other"] == "auto"
    settings.set_kernel("torch")
    thread = threading.Thread(target=other)
    thread.start()
    thread.join()
    assert seen["other"] == "torch"


# ------------------------------------------------------------------------ the dispatch point
def test_torch_needs_no_kernel_and_loads_none(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail() -> None:
        raise AssertionError("the kernel was asked for under 'torch'")

    monkeypatch.setattr(fused, "_build", fail)
    monkeypatch.setattr(fused, "_loaded", False)
    with settings.kernel("torch"):
        assert settings.use_fused() is False
        assert fused.load_fused() is None
        assert fused.unavailable_reason() == "disabled by safe_pilco.settings.kernel('torch')"
        assert fused.is_built()


def test_auto_falls_back_and_fused_raises_where_the_kernel_cannot_be_had(no_kernel) -> None:
    assert settings.use_fused() is False
    with settings.kernel("fused"), pytest.raises(KernelUnavailable) as info:
        settings.use_fused()
    assert isinstance(info.value, SafePilcoError) and isinstance(info.value, RuntimeError)
    assert "C++ compiler 'c++' not found" in str(info.value)
    assert "'auto' or 'torch'" in str(info.value)


def _pilco(n: int = 20, horizon: int = 3) -> PILCO:
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(n, 3, generator=gen, dtype=DT)
    Y = 0.1 * torch.sin(X[:, :2]) + 0.01 * torch.randn(n, 2, generator=gen, dtype=DT)
    model = MGPR(X, Y)
    controller = RBFController(2, 1, 4, max_action=1.0, generator=gen)
    cost = SaturatingCost(torch.ones(2), torch.eye(2))
    return PILCO(model, controller, cost, horizon, torch.zeros(2), 0.01 * torch.eye(2, dtype=DT))


def _se_case() -> tuple[Tensor, Tensor, SETerms]:
    gen = torch.Generator().manual_seed(1)
    n, E, D = 12, 3, 2
    terms = SETerms(
        torch.randn(n, E, generator=gen, dtype=DT),
        0.5 + torch.rand(D, E, generator=gen, dtype=DT),
        0.1 * torch.randn(D, generator=gen, dtype=DT),
        torch.randn(D, n, generator=gen, dtype=DT),
        None,
    )
    return torch.zeros(E, dtype=DT), 0.1 * torch.eye(E, dtype=DT), terms


def test_every_operation_raises_under_fused_without_a_kernel(no_kernel) -> None:
    pilco = _pilco()
    mean, cov, terms = _se_case()
    U = torch.randn(1, 1, 4, 2, dtype=DT)
    args = (U, U.clone(), torch.zeros(1, 1, 4, dtype=DT), torch.ones(1, 1, 4, dtype=DT))
    with settings.kernel("fused"):
        with pytest.raises(KernelUnavailable):
            pilco.expected_cost()  # the rollout
        with pytest.raises(KernelUnavailable):
            se_moment_match_factor(mean, cov, terms)
        with pytest.raises(KernelUnavailable):
            exp_bilinear_sum(*args, args[3].clone())
    with settings.kernel("auto"):  # the same, on the pure-torch path
        assert torch.isfinite(pilco.expected_cost()).all()
        assert torch.isfinite(se_moment_match_factor(mean, cov, terms)[1]).all()


def test_an_operation_the_kernel_does_not_cover_runs_in_torch_even_under_fused(
    no_kernel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Tensors the kernel does not take (as CUDA ones; faked) need no kernel under ``"fused"``:
    each operation checks that it applies before it asks the setting."""
    monkeypatch.setattr(fused, "supports", lambda *tensors: False)
    mean, cov, terms = _se_case()
    with settings.kernel("fused"):
        out = se_moment_match_factor(mean, cov, terms)
        assert torch.isfinite(_pilco().expected_cost()).all()
    assert torch.isfinite(out[1]).all()


def test_the_setting_is_read_per_call_at_each_dispatch_point(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A rollout asks once (then one fused operation), the composed torch path not at all."""
    calls: list[str] = []
    real = settings.use_fused

    def counted() -> bool:
        calls.append(settings.kernel())
        return real()

    monkeypatch.setattr(settings, "use_fused", counted)
    pilco = _pilco()
    with settings.kernel("torch"):
        pilco.expected_cost()
    torch_calls = list(calls)
    assert set(torch_calls) <= {"torch"}
    if fused.load_fused() is None:
        pytest.skip(f"fused kernel unavailable: {fused.unavailable_reason()}")
    calls.clear()
    real_apply = fused_step._PilcoRollout.apply
    applied = {"n": 0}

    def apply(*args: object) -> object:
        applied["n"] += 1
        return real_apply(*args)

    monkeypatch.setattr(fused_step._PilcoRollout, "apply", apply)
    with settings.kernel("fused"):
        pilco.expected_cost()
    assert calls == ["fused"] and applied["n"] == 1
    assert se._fused.load_fused() is not None


def test_the_environment_variable_reaches_a_fresh_process(tmp_path) -> None:
    script = textwrap.dedent(
        """
        from safe_pilco import settings
        from safe_pilco.moments import fused
        print("KERNEL", settings.kernel(), fused.load_fused() is None, fused.unavailable_reason())
        """
    )
    env = {k: v for k, v in os.environ.items() if k != settings.ENV_NO_FUSED}
    env[settings.ENV_KERNEL] = "torch"
    env[fused.ENV_BUILD_DIR] = str(tmp_path)  # nothing may be built there
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "KERNEL torch True disabled by SAFE_PILCO_KERNEL=torch" in done.stdout
    assert not any(tmp_path.iterdir())
