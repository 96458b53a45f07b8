"""Time of the GP model fit: one log evidence + gradient, and a whole ``MGPR.fit``.

Configuration as PILCO's model of a 4-state, 1-action system: ``E = 5`` inputs, ``D = 4``
outputs, float64, ``n`` random transitions. Per ``n``:

* ``evidence``: the median time of one log evidence + gradient with the analytic gradient
  (``safe_pilco.models.evidence.se_log_evidence``, what ``MGPR.fit`` uses) and with autograd
  through the Cholesky factorisation (the composed torch operations, ``--reference``), and the
  largest relative difference of their gradients;
* ``fit``: ``MGPR.fit(restarts, maxiter)`` from the same starting hyperparameters with either
  gradient: the wall time, the evidence evaluations and the final log evidence (summed over
  the outputs in the table).

    python benchmarks/bench_fit.py [--sizes 100 300 1000] [--restarts 2] [--maxiter 100]
        [--repeats 5] [--threads 2] [--no-fit] [--inducing M] [--out FILE]

``--inducing M`` times ``SparseMGPR`` (the FITC evidence, ``fitc_log_evidence``, against
autograd through its composed Woodbury form) instead of the exact ``MGPR``.

Prints a table and writes JSON (default ``benchmarks/results/fit.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path


def problem(n: int, inducing: int | None = None):
    import torch

    from safe_pilco import MGPR
    from safe_pilco.models.sparse import SparseMGPR

    gen = torch.Generator().manual_seed(0)
    X = torch.randn(n, 5, generator=gen, dtype=torch.float64)
    Y = 0.1 * torch.sin(X[:, :4] + X[:, 4:]) + 0.01 * torch.randn(
        n, 4, generator=gen, dtype=torch.float64
    )
    if inducing is not None:
        return SparseMGPR(X, Y, num_inducing=inducing)
    return MGPR(X, Y)


def composed_log_evidence(model, log_ell, log_sf2, raw_noise, *inducing):
    """The reference: the same evidence as torch operations, differentiated by autograd."""
    import torch

    if inducing:  # the FITC evidence of a SparseMGPR
        return model._composed_log_evidence(log_ell, log_sf2, raw_noise, *inducing)

    from safe_pilco.moments.se import se_ard_kernel

    n = model.num_data
    noise = model.noise_floor + raw_noise.exp()
    K = se_ard_kernel(model.X, model.X, (-log_ell).exp(), log_sf2)
    K = K + noise[..., None, None] * torch.eye(n, dtype=K.dtype)
    chol = torch.linalg.cholesky(K)
    alpha = torch.cholesky_solve(model.Y.T[..., None], chol).squeeze(-1)
    log_det = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return -0.5 * (model.Y.T * alpha).sum(-1) - log_det - 0.5 * n * math.log(2 * math.pi)


def time_evidence(model, repeats: int) -> dict[str, float]:
    import torch

    params = [p.detach().clone().requires_grad_(True) for p in model._raw_parameters()]
    paths = {
        "analytic": lambda: model._log_evidence(*params),
        "autograd": lambda: composed_log_evidence(model, *params),
    }
    out: dict[str, float] = {}
    grads = {}
    for name, fn in paths.items():
        grads[name] = torch.autograd.grad(fn().sum(), params)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.autograd.grad(fn().sum(), params)
            times.append(time.perf_counter() - t0)
        out[f"{name}_s"] = sorted(times)[len(times) // 2]
    out["grad_max_rel_diff"] = max(
        float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))
        for a, b in zip(grads["analytic"], grads["autograd"], strict=True)
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--restarts", type=int, default=2)
    parser.add_argument("--maxiter", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-fit", action="store_true", help="time the evidence only")
    parser.add_argument(
        "--inducing", type=int, default=None, help="time SparseMGPR (FITC) with M inducing inputs"
    )
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "fit.json")
    args = parser.parse_args()
    for name in ("restarts", "maxiter", "repeats", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: expected >= 1, got {getattr(args, name)}")
    if min(args.sizes) < 2:
        parser.error(f"--sizes: expected >= 2 transitions, got {args.sizes}")
    if args.inducing is not None and not 1 <= args.inducing <= min(args.sizes):
        parser.error(f"--inducing: expected 1 <= M <= min(--sizes), got {args.inducing}")
    import torch

    torch.set_num_threads(args.threads)
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])  # torch._dynamo's one-time import
    kind = "exact GP" if args.inducing is None else f"FITC, M = {args.inducing}"
    print(f"GP fit ({kind}), E=5, D=4, float64, {args.threads} threads")
    print(
        f"{'n':>6} {'evidence+grad analytic':>23} {'autograd':>10} {'gain':>6} "
        f"{'grad diff':>10} {'fit s':>8} {'autograd':>8} {'evaluations':>13} "
        f"{'log evidence':>20}"
    )
    rows = []
    for n in args.sizes:
        model = problem(n, args.inducing)
        row: dict[str, object] = {"n": n, "inducing": args.inducing}
        row.update(time_evidence(model, args.repeats))
        fit_cols = ""
        if not args.no_fit:
            for path in ("analytic", "autograd"):
                fresh = problem(n, args.inducing)  # the same data and starting point
                calls = 0
                real = (
                    fresh._log_evidence
                    if path == "analytic"
                    else lambda *p, m=fresh: composed_log_evidence(m, *p)
                )

                def counted(*params, real=real):
                    nonlocal calls
                    calls += 1
                    return real(*params)

                fresh._log_evidence = counted  # type: ignore[method-assign]
                t0 = time.perf_counter()
                result = fresh.fit(args.restarts, args.maxiter, seed=0)
                suffix = "" if path == "analytic" else "_autograd"
                row[f"fit{suffix}_s"] = time.perf_counter() - t0
                row[f"fit{suffix}_evidence_calls"] = calls
                row[f"log_evidence{suffix}"] = [float(v) for v in result.log_marginal_likelihood]
            fit_cols = (
                f"{row['fit_s']:>8.2f} {row['fit_autograd_s']:>8.2f} "
                f"{row['fit_evidence_calls']:>5d} / {row['fit_autograd_evidence_calls']:<5d} "
                f"{sum(row['log_evidence']):>10.2f} / {sum(row['log_evidence_autograd']):.2f}"
            )
        gain = row["autograd_s"] / row["analytic_s"]  # type: ignore[operator]
        print(
            f"{n:>6} {row['analytic_s'] * 1e3:>20.1f} ms {row['autograd_s'] * 1e3:>7.1f} ms "
            f"{gain:>5.2f}x {row['grad_max_rel_diff']:>10.1e} {fit_cols}"
        )
        rows.append(row)
    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "threads": args.threads,
        "restarts": args.restarts,
        "maxiter": args.maxiter,
        "repeats": args.repeats,
        "inducing": args.inducing,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
