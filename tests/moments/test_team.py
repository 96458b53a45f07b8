"""The fused kernel's OpenMP regions (``_team.cpp``, issue 26).

The link routes the regions of the kernel's own ``at::parallel_for`` through ``_team.cpp``: a
region of ``n`` threads runs as ``n`` virtual threads claimed by a real team of ``k <= n``
threads, ``k`` sized to the cores other processes leave free. The results must be libgomp's team
of ``n`` bit for bit whatever ``k``; a region must run in the calling thread alone where the
cores are busy; the kernel must survive what a library meets (a forked child, several calling
threads at once, a change of the thread count). Timings are benchmarks/bench_threads.py's.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from safe_pilco.moments import fused

pytestmark = pytest.mark.usefixtures("fused_kernel")
BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
NEEDS = (True, True, True, True, True)


@contextmanager
def _threads(num: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(num)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextmanager
def _backend(name: str) -> Iterator[None]:
    before = fused.parallel_backend()
    fused.set_parallel_backend(name)
    try:
        yield
    finally:
        fused.set_parallel_backend(str(before))


@contextmanager
def _team(threads: int | None) -> Iterator[None]:
    before = fused.set_team_threads(threads)
    try:
        yield
    finally:
        fused.set_team_threads(before)


def _objective(n: int = 120, horizon: int = 4, batch: int = 1) -> list[torch.Tensor]:
    """The policy objective and its gradient (bench_propagation.py's problem, small)."""
    sys.path.insert(0, str(BENCHMARKS))
    from bench_propagation import build_pilco

    pilco = build_pilco(n, horizon, features="angle")
    if batch > 1:
        pilco.controller = pilco.controller.batched(batch, torch.Generator().manual_seed(1))
    J = pilco.expected_cost().sum()
    J.backward()
    return [J.detach(), *(p.grad.clone() for p in pilco.controller.parameters())]


def _pass_inputs(n: int = 300) -> tuple[torch.Tensor, ...]:
    """Inputs of one ``(n, n)`` pass of 2 x 3 pairs (two row ranges at 2 threads)."""
    gen = torch.Generator().manual_seed(0)
    L, P, k = 2, 3, 4
    U = torch.randn(L, P, n, k, generator=gen, dtype=torch.float64) / 2
    V = torch.randn(L, P, n, k, generator=gen, dtype=torch.float64) / 2
    s = torch.randn(L, P, n, generator=gen, dtype=torch.float64) / 2
    ba = torch.randn(L, P, n, generator=gen, dtype=torch.float64)
    bb = torch.randn(L, P, n, generator=gen, dtype=torch.float64)
    return U, V, s, ba, bb


def _needs_wrapping() -> None:
    if fused.parallel_backend() == "serial":
        pytest.skip("this torch's at::parallel_for is not OpenMP: nothing to route")


def _same(got: list[torch.Tensor], want: list[torch.Tensor]) -> bool:
    return len(got) == len(want) and all(torch.equal(a, b) for a, b in zip(got, want, strict=True))


def test_the_link_wraps_the_openmp_entry_points() -> None:
    flags = fused.link_flags()
    if "-fopenmp" not in flags:
        assert flags == []
        return
    for symbol in ("GOMP_parallel", "omp_get_num_threads", "omp_get_thread_num"):
        assert f"-Wl,--wrap={symbol}" in flags
    assert "-Wl,--wrap=_ZN2at18in_parallel_regionEv" in flags
    assert set(fused.link_flags()) >= set(fused._openmp_flags())


@pytest.mark.parametrize("batch", [1, 3])
def test_every_team_size_gives_libgomps_results_bit_for_bit(batch: int) -> None:
    """2 virtual threads on a team of 2, on the calling thread alone, and on libgomp's team."""
    _needs_wrapping()
    assert fused.parallel_backend() == "adaptive"  # the default
    with _threads(2):
        with _team(2):
            before = fused.team_stats()
            on_team = _objective(batch=batch)
            after = fused.team_stats()
        with _team(1):
            alone = _objective(batch=batch)
            assert fused.team_stats()["team_regions"] == after["team_regions"]
        with _backend("openmp"):
            on_openmp = _objective(batch=batch)
    assert after["team_regions"] > before["team_regions"] + 10
    assert after["last_team"] == 2
    assert _same(on_team, on_openmp) and _same(alone, on_openmp)


def test_more_virtual_threads_than_the_team() -> None:
    """4 threads asked for (on 2 cores): 4 virtual threads claimed by teams of 1, 2, 3 and 4
    give libgomp's team of 4 bit for bit."""
    _needs_wrapping()
    with _threads(4):
        with _backend("openmp"):
            want = fused.exp_bilinear_forward(*_pass_inputs(), None, *NEEDS)
            objective = _objective(n=60)
        for team in (1, 2, 3, 4):
            with _team(team):
                got = fused.exp_bilinear_forward(*_pass_inputs(), None, *NEEDS)
                assert _same(list(got), list(want)), team  # type: ignore[arg-type]
                assert _same(_objective(n=60), objective), team


def test_one_thread_opens_no_region() -> None:
    _needs_wrapping()
    with _threads(1):
        before = fused.team_stats()
        _objective()
        after = fused.team_stats()
    assert after["team_regions"] == before["team_regions"]
    assert after["serial_regions"] == before["serial_regions"]


def _spin(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="free cores come from /proc")
def test_the_team_shrinks_to_the_free_cores() -> None:
    """With every allowed CPU taken by a busy process, the regions run in the calling thread
    (after at most a window or two of sampling); the free cores are then counted below 1."""
    _needs_wrapping()
    cpus = len(os.sched_getaffinity(0))
    script = "import time\nend = time.monotonic() + 60\nwhile time.monotonic() < end: pass"
    busy = [subprocess.Popen([sys.executable, "-c", script]) for _ in range(cpus)]
    try:
        time.sleep(0.5)
        args = _pass_inputs()
        with _threads(2):
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                fused.exp_bilinear_forward(*args, None, *NEEDS)
                time.sleep(0.12)  # a new window
                before = fused.team_stats()["serial_regions"]
                fused.exp_bilinear_forward(*args, None, *NEEDS)
                if fused.team_stats()["serial_regions"] > before:
                    break
            else:
                pytest.fail(f"the regions kept a team beside {cpus} busy processes")
        free = fused.team_stats()["free_cores"]
        assert free is not None and free < 1.5
    finally:
        for proc in busy:
            proc.kill()
        for proc in busy:
            proc.wait()


def test_several_calling_threads_at_once() -> None:
    """The (n, n) pass releases the GIL: calls from four threads at once each give the
    single-threaded call's result."""
    _needs_wrapping()
    args = _pass_inputs()
    with _threads(2):
        want = fused.exp_bilinear_forward(*args, None, *NEEDS)
        results: list[object] = [None] * 4
        errors: list[BaseException] = []

        def call(i: int) -> None:
            try:
                for _ in range(20):
                    results[i] = fused.exp_bilinear_forward(*args, None, *NEEDS)
            except BaseException as exc:  # reported below
                errors.append(exc)

        workers = [threading.Thread(target=call, args=(i,)) for i in range(4)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(timeout=120)
    assert not errors and not any(w.is_alive() for w in workers)
    for got in results:
        assert _same(list(got), list(want))  # type: ignore[arg-type]


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_a_forked_child_runs_its_regions_alone() -> None:
    """A child forked after regions ran on a team gets the parent's results. (Only the
    kernel's pass runs in parallel here: libgomp itself cannot run a team in a child forked
    after it ran one, so the child's team is forced to its calling thread.)"""
    script = textwrap.dedent(
        f"""
        import os, sys, torch
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_team import NEEDS, _pass_inputs
        from safe_pilco.moments import fused

        torch.set_num_threads(2)
        fused.set_team_threads(2)
        args = _pass_inputs()
        want = fused.exp_bilinear_forward(*args, None, *NEEDS)
        assert fused.team_stats()["team_regions"] >= 1
        pid = os.fork()
        if pid == 0:
            fused.set_team_threads(1)
            got = fused.exp_bilinear_forward(*args, None, *NEEDS)
            os._exit(0 if all(torch.equal(a, b) for a, b in zip(got, want)) else 3)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0, status
        print("FORK OK")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "FORK OK" in done.stdout


def test_controls_refuse_what_they_do_not_know() -> None:
    with pytest.raises(ValueError, match="expected 'adaptive' or 'openmp'"):
        fused.set_parallel_backend("pool")
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="expected an integer >= 1 or None"):
            fused.set_team_threads(bad)  # type: ignore[arg-type]
    assert fused.set_team_threads(3) is None
    assert fused.set_team_threads(None) == 3
