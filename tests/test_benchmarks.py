"""Tests of the benchmark scripts' own logic (not of any timing): the scaling figure."""

from __future__ import annotations

import json
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def plot_scaling():
    return runpy.run_path(str(REPO / "benchmarks" / "plot_scaling.py"), run_name="plot_scaling")


def _write(path: Path, rows: list[dict], reference: dict | None = None) -> Path:
    meta = {"reference_tf_s_gib": reference} if reference else {}
    path.write_text(json.dumps({"meta": meta, "rows": rows}))
    return path


def _row(n: int, model: str = "exact", path: str = "fused", horizon: int = 40, s: float = 1.0):
    return {
        "n": n,
        "model": model,
        "horizon": horizon,
        "path": path,
        "median_s": s,
        "min_s": s,
        "peak_rss_gib": 0.1 * n / 100,
        "factorise_s": 0.0,
    }


def test_scaling_figure_draws_every_implementation_and_the_reference(plot_scaling, tmp_path):
    exact = _write(
        tmp_path / "p.json",
        [_row(300, s=0.2), _row(100, s=0.1), _row(100, path="torch", s=0.5)],
        {"100": [0.28, 0.9]},
    )
    sparse = _write(tmp_path / "s.json", [_row(1000, "sparse-300", s=0.3)])
    horizon = _write(tmp_path / "h.json", [_row(1000, horizon=20), _row(1000, horizon=80)])
    _fig, data = plot_scaling["plot_scaling"](exact, sparse, horizon)
    curves = data["curves"]
    assert curves["exact, fused rollout (default)"] == ([100.0, 300.0], [0.1, 0.2], [0.1, 0.3])
    assert curves["exact, pure torch"][1] == [0.5]
    assert curves["sparse FITC, M = 300"][0] == [1000.0]
    assert data["reference"] == {100: (0.28, 0.9)}
    assert data["horizon n=1000"][0] == [20, 80]
    out = tmp_path / "fig.png"
    assert (
        plot_scaling["main"](
            [
                "--exact",
                str(exact),
                "--sparse",
                str(sparse),
                "--horizon",
                str(horizon),
                "--out",
                str(out),
                "--dpi",
                "30",
            ]
        )
        == 0
    )
    assert out.stat().st_size > 0


def test_scaling_figure_without_results_says_what_it_looked_for(plot_scaling, tmp_path, capsys):
    missing = tmp_path / "none.json"
    rc = plot_scaling["main"](
        [
            "--exact",
            str(missing),
            "--sparse",
            str(missing),
            "--horizon",
            str(missing),
            "--out",
            str(tmp_path / "x.png"),
        ]
    )
    assert rc == 1
    assert "no benchmark results" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert plot_scaling["main"](["--exact", str(bad), "--out", str(tmp_path / "x.png")]) == 1


def test_scaling_figure_splits_a_path_by_row_pass_only_when_several_were_timed(
    plot_scaling, tmp_path
):
    rows = [
        {**_row(100, s=0.1), "isa": "avx512"},
        {**_row(300, s=0.2), "isa": "avx512"},
        {**_row(100, s=0.3), "isa": "avx2"},
        {**_row(100, path="kernel", s=0.4), "isa": "avx512"},
    ]
    _fig, data = plot_scaling["plot_scaling"](_write(tmp_path / "p.json", rows), None, None)
    curves = data["curves"]
    assert curves["exact, fused rollout (default), avx512"][1] == [0.1, 0.2]
    assert curves["exact, fused rollout (default), avx2"][1] == [0.3]
    assert curves["exact, (n, n) kernel only"][1] == [0.4]  # one row pass: no suffix
    assert "exact, fused rollout (default)" not in curves


def test_propagation_rounds_merge_into_one_row_per_configuration():
    bench = runpy.run_path(str(REPO / "benchmarks" / "bench_propagation.py"), run_name="bench")
    found = [
        {**_row(300, s=0.3), "min_s": 0.25, "peak_rss_gib": 0.2},
        {**_row(300, s=0.1), "min_s": 0.09, "peak_rss_gib": 0.4},
        {**_row(300, s=0.2), "min_s": 0.15, "peak_rss_gib": 0.3},
    ]
    row = bench["_merge_rounds"](found)
    assert row["median_s"] == 0.2 and row["min_s"] == 0.09 and row["peak_rss_gib"] == 0.4
    assert row["round_medians_s"] == [0.3, 0.1, 0.2]
    assert row["n"] == 300 and row["path"] == "fused"


def test_propagation_benchmark_times_the_state_and_its_angle_features(tmp_path):
    """A tiny run of the script: one row per feature map, each with its own label."""
    out = tmp_path / "propagation.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "bench_propagation.py"), "--sizes", "20"]
    cmd += ["--paths", "fused", "--features", "none", "angle", "--repeats", "1"]
    cmd += ["--horizon", "2", "--threads", "1", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [(r["features"], r["n"], r["path"]) for r in rows] == [
        ("none", 20, "fused"),
        ("angle", 20, "fused"),
    ]
    assert all(r["median_s"] > 0 for r in rows)
    assert "   angle" in done.stdout


def test_propagation_benchmark_takes_the_state_dim_and_the_controller_size(tmp_path):
    out = tmp_path / "propagation.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "bench_propagation.py"), "--sizes", "15"]
    cmd += ["--paths", "fused", "--features", "angles2", "--state-dim", "5", "--basis", "7"]
    cmd += ["--repeats", "1", "--horizon", "2", "--threads", "1", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert (row["features"], row["state_dim"], row["basis"]) == ("angles2", 5, 7)
    assert "D=5, F=1, RBF 7" in done.stdout
    bad = subprocess.run([*cmd[:2], "--state-dim", "1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--state-dim: expected >= 2" in bad.stderr


def test_fit_benchmark_times_both_gradients_and_a_fit(tmp_path):
    out = tmp_path / "fit.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "bench_fit.py"), "--sizes", "30"]
    cmd += ["--restarts", "1", "--maxiter", "3", "--repeats", "1", "--threads", "1"]
    cmd += ["--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["n"] == 30 and row["analytic_s"] > 0 and row["autograd_s"] > 0
    assert row["grad_max_rel_diff"] < 1e-9  # the two gradients agree
    assert row["fit_evidence_calls"] >= 3 and len(row["log_evidence"]) == 4
    assert row["fit_autograd_s"] > 0 and len(row["log_evidence_autograd"]) == 4
    bad = subprocess.run([*cmd[:2], "--sizes", "1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--sizes: expected >= 2 transitions" in bad.stderr


def test_scaling_figure_joins_several_exact_files(plot_scaling, tmp_path):
    small = _write(tmp_path / "a.json", [_row(100, s=0.1)], {"100": [0.28, 0.9]})
    large = _write(tmp_path / "b.json", [_row(3000, s=9.0)])
    _fig, data = plot_scaling["plot_scaling"]([small, large], None, None)
    assert data["curves"]["exact, fused rollout (default)"][:2] == ([100.0, 3000.0], [0.1, 9.0])
    assert data["reference"] == {100: (0.28, 0.9)}


@pytest.fixture(scope="module")
def ab_builds():
    return runpy.run_path(str(REPO / "benchmarks" / "ab_builds.py"), run_name="ab_builds")


def test_ab_builds_finds_the_one_extension_file(ab_builds, tmp_path):
    find = ab_builds["find_build"]
    one = (
        tmp_path / "a" / "safe_pilco_fused_avx2_0123456789" / "safe_pilco_fused_avx2_0123456789.so"
    )
    one.parent.mkdir(parents=True)
    one.write_bytes(b"")
    assert find(tmp_path / "a") == one and find(one) == one
    with pytest.raises(ValueError, match=r"expected one safe_pilco_fused_\*\.so .* found 0"):
        find(tmp_path / "missing")
    two = tmp_path / "a" / "other" / "safe_pilco_fused_base_9876543210.so"
    two.parent.mkdir()
    two.write_bytes(b"")
    with pytest.raises(ValueError, match="found 2"):
        find(tmp_path / "a")


@pytest.mark.parametrize("restarts", [1, 3])
def test_ab_builds_times_both_builds_alternately(ab_builds, fused_kernel, restarts):
    """The same build on both sides (one controller, or a batch of them as ``--restarts``
    makes): both timed, and their covariances identical."""
    import torch

    bench = runpy.run_path(str(REPO / "benchmarks" / "bench_propagation.py"), run_name="bench")
    pilco = bench["build_pilco"](12, 3, "exact", "angle", 4, 6)
    if restarts > 1:
        pilco.controller = pilco.controller.batched(restarts, torch.Generator().manual_seed(1))
    row = ab_builds["compare"]({"this": fused_kernel, "other": fused_kernel}, pilco, 2)
    for name in ("this", "other"):
        assert row[name]["forward_ms"] > 0 and row[name]["backward_ms"] > 0
    assert row["max_abs_cov_difference"] == 0.0


def test_ab_builds_refuses_this_checkouts_own_build(fused_kernel):
    cmd = [sys.executable, str(REPO / "benchmarks" / "ab_builds.py"), "--other"]
    done = subprocess.run([*cmd, fused_kernel.__file__], capture_output=True, text=True)
    assert done.returncode == 2 and "is this checkout's own build" in done.stderr


@pytest.fixture(scope="module")
def precision():
    return runpy.run_path(str(REPO / "benchmarks" / "precision.py"), run_name="precision")


def test_precision_reference_sums_match_the_formula_in_float64(precision):
    """The high-precision pair sums against the formula evaluated directly in float64 on small,
    well-conditioned inputs (M applies to the first pair only)."""
    import torch

    gen = torch.Generator().manual_seed(3)
    P, n, m, k = 2, 4, 3, 3
    U = 0.3 * torch.randn(P, n, k, generator=gen, dtype=torch.float64)
    V = 0.3 * torch.randn(P, m, k, generator=gen, dtype=torch.float64)
    s = 0.3 * torch.randn(P, m, generator=gen, dtype=torch.float64)
    ba = torch.randn(P, n, generator=gen, dtype=torch.float64)
    bb = torch.randn(P, m, generator=gen, dtype=torch.float64)
    M = torch.randn(1, n, m, generator=gen, dtype=torch.float64)
    Q = torch.exp(U @ V.transpose(-1, -2) + s[:, None, :])
    W = ba[:, :, None] * bb[:, None, :]
    W[0] -= M[0]
    want = (W * Q).sum((-1, -2)).tolist()
    got = precision["reference_sums"](U, V, s, ba, bb, M, 30)
    assert got == pytest.approx(want, rel=1e-13, abs=1e-15)


def test_precision_check_on_a_well_conditioned_problem(tmp_path):
    """A tiny run of the script: on the synthetic problem (cond(K + s2 I) ~ 1e2) every pair sum of
    both implementations is accurate to rounding and the three paths' S_1 agree."""
    out = tmp_path / "precision.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "precision.py"), "--n", "12"]
    cmd += ["--dps", "30", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    pairs = result["pairs"]
    assert [p["pair"] for p in pairs] == list(range(10))  # D = 4 outputs
    assert max(p["torch_rel_err"] for p in pairs) < 1e-11
    if result["meta"]["kernel_available"]:
        assert max(p["cpp_rel_err"] for p in pairs) < 1e-11
    assert max(result["step1_cov_rel_diff"].values()) < 1e-11
    assert "step-1 covariance" in done.stdout
    bad = subprocess.run(
        [*cmd[:2], "--run", str(tmp_path / "none")], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--run: " in bad.stderr and "not a run directory" in bad.stderr
