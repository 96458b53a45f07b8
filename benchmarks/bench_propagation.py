"""Wall time and peak memory of one ``expected_cost()`` + backward (PILCO's policy objective).

Configuration (issue 2): state dim 4, action dim 1, RBF controller with 50 basis functions,
T = 40, float64, 2 threads, n training transitions of a smooth synthetic dynamics model.
Each (n, path) runs in a fresh subprocess so that its peak resident memory (``ru_maxrss``) is
its own. ``torch`` is the pure-torch moment-matching path, ``fused`` (the default) the whole
rollout as one C++ operation (``safe_pilco/moments/_se_moments.cpp``) around the kernel of the
``(n, n)`` pass (``safe_pilco/moments/_fused.cpp``, built on first use): the kernel setting
``"torch"`` / ``"fused"`` (:mod:`safe_pilco.settings`). Older results also have ``kernel`` rows
(only the ``(n, n)`` pass in C++, in the composed torch step), a path no longer selectable since
the one switch of issue 22. The TF/GPflow reference times are the ones measured on this kind of
machine (issue 2).

    python benchmarks/bench_propagation.py [--sizes 100 300 1000] [--paths torch fused]
        [--isas auto default avx512] [--models exact sparse-300] [--horizons 20 40 80]
        [--features none angle angles2] [--state-dim 4] [--basis 50] [--repeats 5] [--rounds 3]
        [--threads 2] [--out FILE]

``--rounds K`` times every configuration K times, round after round, so that a drift of the
machine's speed during the run hits all of them alike; a row's ``median_s`` is then the median
of its rounds' medians (each in ``round_medians_s``).

``--isas`` times the C++ paths with each row pass of the ``(n, n)`` kernel: ``auto`` (the
library's choice: AVX-512 where the CPU has it), ``default`` (the build's AVX2 or baseline pass)
or ``avx512``; the ``isa`` column says which one ran.

``--features angle`` makes the state's last coordinate an angle, as the cart-pole's: the
controller and the GP read ``[x_0, x_1, x_2, sin θ, cos θ]`` (PILCO's features, 5 inputs), so each
step also propagates the sine/cosine moments (``none``, the default, is the configuration above);
``angles2`` makes the last two coordinates angles. ``--state-dim`` and ``--basis`` change the
state dim and the RBF controller's size: the cart-double-pendulum's shape is ``--state-dim 6
--features angles2 --basis 200 --horizon 100`` (GP inputs: 4 + 4 features and the action).

``--models sparse-M`` times the FITC sparse GP (:class:`~safe_pilco.models.SparseMGPR`) with
``M`` inducing inputs drawn from the data (sizes below ``M`` are skipped); ``factorise_s`` in the
JSON is the one-off cost of the posterior factorisation (``O(n M²)`` sparse, ``O(n³)`` exact).

Prints a table and writes JSON (default ``benchmarks/results/propagation.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

#: The implementations :func:`select_path` chooses between.
PATHS = ("torch", "fused")

#: Measured on this kind of machine for the public TensorFlow/GPflow implementation (issue 2).
REFERENCE_TF = {100: (0.28, 0.9), 300: (1.5, 2.1), 1000: (22.8, 14.3)}


def build_pilco(
    n: int,
    horizon: int,
    model_kind: str = "exact",
    features: str = "none",
    state_dim: int = 4,
    basis: int = 50,
):
    """The benchmark's problem: a ``PILCO`` with an exact (or ``sparse-M``) GP of ``n`` transitions
    of a smooth synthetic model, an RBF controller of ``basis`` functions and, with ``features``
    ``angle``/``angles2``, the last one or two state coordinates as angles."""
    import torch

    from safe_pilco import MGPR, PILCO, RBFController, SaturatingCost
    from safe_pilco.models import SparseMGPR
    from safe_pilco.policy.features import StateFeatures

    gen = torch.Generator().manual_seed(0)
    D, F = state_dim, 1
    angles = {"none": 0, "angle": 1, "angles2": 2}[features]
    state_features = StateFeatures(D, tuple(range(D - angles, D)))
    n_in = len(state_features.model_dims)  # type: ignore[arg-type]
    X = torch.randn(n, n_in + F, generator=gen, dtype=torch.float64)
    Y = 0.1 * torch.sin(X[:, :D] + X[:, -1:]) + 0.01 * torch.randn(
        n, D, generator=gen, dtype=torch.float64
    )
    hyper = {
        "lengthscales": torch.full((n_in + F,), 1.5),
        "signal_variance": torch.full((D,), 0.01),
        "noise_variance": torch.full((D,), 1e-4),
    }
    if model_kind == "exact":
        model = MGPR(X, Y, **hyper)
    else:  # "sparse-M": FITC with M inducing inputs drawn from the data
        model = SparseMGPR(X, Y, int(model_kind.split("-")[1]), **hyper)
    controller = RBFController(n_in, F, basis, max_action=1.0, generator=gen)
    cost = SaturatingCost(torch.ones(D), torch.eye(D))
    return PILCO(
        model,
        controller,
        cost,
        horizon,
        torch.zeros(D),
        0.01 * torch.eye(D, dtype=torch.float64),
        features=state_features,
    )


def select_path(path: str) -> Callable[[], None]:
    """Switch the library to one implementation of the rollout: ``torch`` (no C++ at all) or
    ``fused`` (the whole rollout as one C++ operation with a hand-derived backward; required):
    :func:`safe_pilco.settings.set_kernel`. Returns a function that puts the previous setting
    back. (The ``kernel`` path of sessions 1-2, the composed torch step with only the ``(n, n)``
    pass in C++, went with the per-level switches: issue 22.)"""
    from safe_pilco import settings

    if path not in PATHS:
        raise ValueError(f"path: expected one of {PATHS}, got {path!r}")
    saved = settings.set_kernel("torch" if path == "torch" else "fused")

    def restore() -> None:
        settings.set_kernel(saved)

    return restore


def measure(
    n: int,
    repeats: int,
    threads: int,
    horizon: int,
    path: str,
    model_kind: str = "exact",
    isa: str = "auto",
    features: str = "none",
    state_dim: int = 4,
    basis: int = 50,
) -> dict[str, float | int | str]:
    import torch

    from safe_pilco.moments.fused import fused_available, set_kernel_isa

    torch.set_num_threads(threads)
    select_path(path)
    isa_used = "-"
    if path != "torch":
        if not fused_available():
            raise SystemExit("the fused kernel is not available on this machine")
        isa_used = set_kernel_isa(isa)
    pilco = build_pilco(n, horizon, model_kind, features, state_dim, basis)
    model, controller = pilco.model, pilco.controller
    t_factor = time.perf_counter()
    model.posterior_terms()  # the factorisation is cached across objective evaluations
    t_factor = time.perf_counter() - t_factor

    def once() -> float:
        controller.zero_grad()
        t0 = time.perf_counter()
        value = pilco.expected_cost()
        value.backward()
        return time.perf_counter() - t0

    once()  # warm-up
    times = sorted(once() for _ in range(repeats))
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {
        "n": n,
        "model": model_kind,
        "features": features,
        "state_dim": state_dim,
        "basis": basis,
        "horizon": horizon,
        "path": path,
        "isa": isa_used,
        "factorise_s": t_factor,
        "median_s": times[len(times) // 2],
        "min_s": times[0],
        "peak_rss_gib": peak_gib,
    }


def _merge_rounds(found: list[dict]) -> dict:
    """One row from the rounds of one configuration: the median of the rounds' medians, the
    smallest time and the largest peak memory seen; ``round_medians_s`` keeps each round's."""
    medians = sorted(r["median_s"] for r in found)
    row = dict(found[0])
    row["median_s"] = medians[len(medians) // 2]
    row["min_s"] = min(r["min_s"] for r in found)
    row["peak_rss_gib"] = max(r["peak_rss_gib"] for r in found)
    row["round_medians_s"] = [r["median_s"] for r in found]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="time every configuration this many times, interleaved (default 1)",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "propagation.json"
    )
    parser.add_argument(
        "--paths",
        nargs="+",
        default=list(PATHS),
        choices=list(PATHS),
        help="implementations to time (default: both)",
    )
    parser.add_argument(
        "--isas",
        nargs="+",
        default=["auto"],
        choices=["auto", "default", "avx512"],
        help="row passes of the C++ kernel to time: auto (AVX-512 where the CPU has it), "
        "default (the build's AVX2 or baseline pass), avx512 (default: auto)",
    )
    parser.add_argument(
        "--models",
        nargs="+",
        default=["exact"],
        help="'exact' and/or 'sparse-M' (FITC with M inducing inputs), e.g. sparse-300",
    )
    parser.add_argument(
        "--horizons", type=int, nargs="+", help="several horizons (overrides --horizon)"
    )
    parser.add_argument(
        "--features",
        nargs="+",
        default=["none"],
        choices=["none", "angle", "angles2"],
        help="what the controller and the GP read: the state (none, the default) or, with the "
        "last coordinate an angle (angle) or the last two (angles2), the other coordinates and "
        "the angles' sines and cosines",
    )
    parser.add_argument("--state-dim", type=int, default=4, help="state dim (default 4)")
    parser.add_argument(
        "--basis", type=int, default=50, help="RBF controller basis functions (default 50)"
    )
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--path", default="torch", help=argparse.SUPPRESS)
    parser.add_argument("--model", default="exact", help=argparse.SUPPRESS)
    parser.add_argument("--isa", default="auto", help=argparse.SUPPRESS)
    parser.add_argument("--feature", default="none", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        row = measure(
            args.worker,
            args.repeats,
            args.threads,
            args.horizon,
            args.path,
            args.model,
            args.isa,
            args.feature,
            args.state_dim,
            args.basis,
        )
        print(json.dumps(row))
        return
    for kind in args.models:
        if kind != "exact" and not (kind.startswith("sparse-") and kind[7:].isdigit()):
            parser.error(f"--models: expected 'exact' or 'sparse-M', got {kind!r}")
    if args.state_dim < 2 or args.basis < 1:
        parser.error(
            f"--state-dim: expected >= 2 and --basis >= 1, got {args.state_dim} and {args.basis}"
        )
    if args.rounds < 1:
        parser.error(f"--rounds: expected a positive count, got {args.rounds}")
    configs = [
        (horizon, kind, feat, n, path, isa)
        for horizon in args.horizons or [args.horizon]
        for kind in args.models
        for feat in args.features
        for n in args.sizes
        if kind == "exact" or int(kind[7:]) <= n
        for path in args.paths
        for isa in (args.isas if path != "torch" else ["auto"])
    ]
    # Each round times every configuration once, so that a change of the machine's speed during
    # the run (a shared VM) hits all of them alike; a row's median is over its rounds' medians.
    runs: dict[tuple, list[dict]] = {config: [] for config in configs}
    for _ in range(args.rounds):
        for config in configs:
            horizon, kind, feat, n, path, isa = config
            cmd = [sys.executable, __file__, "--worker", str(n), "--path", path]
            cmd += ["--repeats", str(args.repeats), "--threads", str(args.threads)]
            cmd += ["--horizon", str(horizon), "--model", kind, "--isa", isa, "--feature", feat]
            cmd += ["--state-dim", str(args.state_dim), "--basis", str(args.basis)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True)
            runs[config].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rows = [_merge_rounds(found) for found in runs.values()]
    import torch

    print(
        f"expected_cost() + backward, D={args.state_dim}, F=1, RBF {args.basis}, float64, "
        f"{args.threads} threads"
    )
    print(
        f"{'model':>10} {'features':>8} {'T':>4} {'n':>6} {'kernel':>7} {'isa':>8} "
        f"{'median s':>9} {'min s':>7} {'peak GiB':>9} {'TF s':>6} {'speed-up':>9}"
    )
    for row in rows:
        shape = (row.get("features", "none"), row.get("state_dim", 4), row.get("basis", 50))
        plain = shape == ("none", 4, 50)  # the configuration the TF times are for
        ref = REFERENCE_TF.get(row["n"]) if row["horizon"] == 40 and plain else None
        ratio = f"{ref[0] / row['median_s']:.1f}x" if ref else "-"
        ref_s = f"{ref[0]:.2f}" if ref else "-"
        print(
            f"{row['model']:>10} {row.get('features', 'none'):>8} {row['horizon']:>4} "
            f"{row['n']:>6} {row['path']:>7} "
            f"{row.get('isa', '-'):>8} "
            f"{row['median_s']:>9.3f} {row['min_s']:>7.3f} {row['peak_rss_gib']:>9.2f} "
            f"{ref_s:>6} {ratio:>9}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "threads": args.threads,
        "state_dim": args.state_dim,
        "basis": args.basis,
        "horizons": args.horizons or [args.horizon],
        "models": args.models,
        "features": args.features,
        "repeats": args.repeats,
        "rounds": args.rounds,
        "reference_tf_s_gib": {str(k): v for k, v in REFERENCE_TF.items()},
    }
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
