"""Accuracy of the ``(n, n)`` pair sums and of one propagation step on a given problem.

The GP moment matching's second moments are sums ``y_ab = Σ_ij (β_a,i β_b,j − M_ij) Q_ij`` of
terms much larger than their result when ``(K + σ²I)⁻¹`` is ill-conditioned, so the C++ and
pure-torch implementations, each exact in exact arithmetic, agree on a real model far less
closely than the tests' 1e-11 on benign inputs. This script takes the first propagation step of
a problem, captures the dynamics GP's pair-sum inputs (float64) from the pure-torch path,
evaluates the sums at ``--dps`` decimal digits with mpmath, and reports each implementation's
relative error per output pair; it also compares the step-1 covariance of the two paths
(``fused``, ``torch``; see ``bench_propagation.py``) relative to its largest entry.

    python benchmarks/precision.py [--run RUN_DIR] [--n 100] [--dps 40] [--out FILE]

``--run`` restores a run directory's problem (``safe_pilco.experiment.loop.load_run`` / ``LearningLoop.pilco``: its
GP, controller and initial state); without it the problem is ``bench_propagation.py``'s synthetic
one with ``--n`` transitions. The mpmath pass costs about 0.25 s per 1000 entries (about 50 s
for n = 200). Prints a table and writes JSON (default ``benchmarks/results/precision.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import sys
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


@contextlib.contextmanager
def _path(path: str) -> Iterator[None]:
    """``bench_propagation.select_path(path)`` for the duration of the block."""
    from bench_propagation import select_path

    restore = select_path(path)
    try:
        yield
    finally:
        restore()


def first_step_covariances(pilco) -> dict[str, object]:
    """``S_1`` of the two paths (``fused``, ``torch``)."""
    import torch

    out = {}
    for name in ("fused", "torch"):
        with _path(name), torch.no_grad():
            out[name] = pilco.propagate(1)[1][..., 1, :, :]
    return out


def capture_pair_inputs(pilco) -> tuple:
    """``(U, V, s, β_a, β_b, M)`` of the first pair sum with an ``M`` (the dynamics GP's, the
    controller's has none) in one pure-torch step, batch entry 0."""
    import torch

    from safe_pilco.moments import se

    captured: list[tuple] = []
    original = se._exp_bilinear_forward_torch

    def capture(U, V, s, beta_a, beta_b, M, *needs):
        if M is not None and M.numel() > 0 and not captured:
            captured.append(tuple(t.detach().clone() for t in (U, V, s, beta_a, beta_b, M)))
        return original(U, V, s, beta_a, beta_b, M, *needs)

    se._exp_bilinear_forward_torch = capture
    try:
        with _path("torch"), torch.no_grad():
            pilco.propagate(1)
    finally:
        se._exp_bilinear_forward_torch = original
    if not captured:
        raise RuntimeError("the step computed no pair sum with M (a dynamics GP without inv_k?)")
    U, V, s, beta_a, beta_b, M = captured[0]
    flat = lambda t, core: t.reshape(-1, *t.shape[-core:])[0]  # noqa: E731
    M0 = M.reshape(-1, *M.shape[-3:])[0]
    return flat(U, 3), flat(V, 3), flat(s, 2), flat(beta_a, 2), flat(beta_b, 2), M0


def reference_sums(U, V, s, beta_a, beta_b, M, dps: int) -> list[float]:
    """``y_p = Σ_ij (β_a[p, i] β_b[p, j] − M[p, i, j]) exp(U[p, i]·V[p, j] + s[p, j])`` at ``dps``
    digits (``M`` applies to the pairs ``p < M.shape[0]``), rounded to float64."""
    import mpmath

    mpmath.mp.dps = dps
    sums = []
    for p in range(U.shape[0]):
        u, v, sp = U[p].tolist(), V[p].tolist(), s[p].tolist()
        ba, bb = beta_a[p].tolist(), beta_b[p].tolist()
        mp_ = M[p].tolist() if p < M.shape[0] else None
        total = mpmath.mpf(0)
        for i, ui in enumerate(u):
            ui_mp = [mpmath.mpf(x) for x in ui]
            for j, vj in enumerate(v):
                expo = mpmath.mpf(sp[j]) + mpmath.fsum(
                    a * b for a, b in zip(ui_mp, vj, strict=True)
                )
                weight = mpmath.mpf(ba[i]) * bb[j] - (mp_[i][j] if mp_ is not None else 0)
                total += weight * mpmath.exp(expo)
        sums.append(float(total))
    return sums


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", type=Path, default=None)
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--dps", type=int, default=40)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "precision.json"
    )
    args = parser.parse_args()
    import torch

    from safe_pilco.moments import fused, se

    torch.set_num_threads(args.threads)
    if args.run is not None:
        from safe_pilco.experiment.config import ConfigError
        from safe_pilco.experiment.loop import load_run

        try:
            pilco = load_run(args.run).pilco()
        except (ConfigError, ValueError) as exc:
            parser.error(f"--run: {exc}")
        problem = f"run {args.run}"
    else:
        from bench_propagation import build_pilco

        pilco = build_pilco(args.n, 1)
        problem = f"bench_propagation's synthetic problem, n = {args.n}"
    U, V, s, beta_a, beta_b, M = capture_pair_inputs(pilco)
    n = U.shape[1]
    inv_k = pilco.model.posterior_terms().inv_k
    eig = torch.linalg.eigvalsh(inv_k)
    conditions = (eig.max(-1).values / eig.min(-1).values).tolist()
    t0 = time.perf_counter()
    ref = reference_sums(U, V, s, beta_a, beta_b, M, args.dps)
    ref_s = time.perf_counter() - t0
    needs = (False,) * 5
    y_torch = se._exp_bilinear_forward_torch(
        U[None], V[None], s[None], beta_a[None], beta_b[None], M, *needs
    )[0][0]
    rows = []
    print(
        f"{problem}: {U.shape[0]} output pairs, n = {n}, cond(K + s2 I) per output "
        + ", ".join(f"{c:.1e}" for c in conditions)
    )
    print(f"{'pair':>4} {'reference':>24} {'C++ rel err':>12} {'torch rel err':>14}")
    y_cpp = None
    if fused.fused_available():
        y_cpp = fused.exp_bilinear_forward(
            U[None], V[None], s[None], beta_a[None], beta_b[None], M, *needs
        )[0][0]
    for p, r in enumerate(ref):
        scale = abs(r) if r != 0 else 1.0
        e_torch = abs(float(y_torch[p]) - r) / scale
        e_cpp = None if y_cpp is None else abs(float(y_cpp[p]) - r) / scale
        cpp_text = "-" if e_cpp is None else f"{e_cpp:.1e}"
        print(f"{p:>4} {r:>24.16e} {cpp_text:>12} {e_torch:>14.1e}")
        rows.append({"pair": p, "reference": r, "cpp_rel_err": e_cpp, "torch_rel_err": e_torch})
    covs = first_step_covariances(pilco)
    top = float(covs["torch"].abs().max())
    diffs = {
        f"{a}_vs_{b}": float((covs[a] - covs[b]).abs().max()) / top for a, b in [("fused", "torch")]
    }
    print(
        "step-1 covariance, max |difference| / max |S_1|: "
        + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items())
    )
    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "problem": problem,
        "n": n,
        "dps": args.dps,
        "reference_seconds": ref_s,
        "kernel_available": y_cpp is not None,
        "condition_numbers": conditions,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"meta": meta, "pairs": rows, "step1_cov_rel_diff": diffs}, indent=2)
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
