"""The fused rollout of two builds of the C++ extension, timed in one process, alternately.

This shared VM changes speed by up to 2× within minutes, so two commits timed in two processes
(or even in alternating ones) can differ by more than the change being measured. This script loads
this checkout's extension and another build of it (``--other``: a built ``safe_pilco_fused_*.so``,
or a folder holding one, e.g. the ``SAFE_PILCO_BUILD_DIR`` of another checkout), prepares the
problem of ``bench_propagation.py`` once, and calls ``pilco_rollout_forward`` followed by
``pilco_rollout_backward`` (gradients for the controller) of each build in turn, so that both see
the same machine. It prints the medians and the largest difference of the predicted covariances
(rounding-level for builds of equivalent code) and writes JSON.

    python benchmarks/ab_builds.py --other DIR_OR_SO [--sizes 100 300 1000] [--repeats 11]
        [--features none] [--state-dim 4] [--basis 50] [--horizon 40] [--restarts 1]
        [--threads 2] [--out FILE]

``--restarts R`` times a batch of R controllers (``Controller.batched``, the kernel's leading
controller dimension) instead of one.

Builds from before the fused rollout read state features (be2dd06 and older) take the plain
state only (``--features none``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path
from types import ModuleType

sys.path.insert(0, str(Path(__file__).parent))
from bench_propagation import build_pilco


def find_build(path: Path) -> Path:
    """The extension file at ``path``: the file itself, or the one ``safe_pilco_fused_*.so``
    below the folder ``path`` (``ValueError`` when there is none or several)."""
    if path.is_file():
        return path
    found = sorted(path.glob("**/safe_pilco_fused_*.so")) if path.is_dir() else []
    if len(found) != 1:
        raise ValueError(
            f"--other: expected one safe_pilco_fused_*.so in {path}, found {len(found)}"
            + (f": {[str(f) for f in found]}" if found else "")
        )
    return found[0]


def load_build(path: Path) -> ModuleType:
    """Import the extension file ``path`` under its own name (its ``PyInit_`` symbol)."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    if spec is None or spec.loader is None:
        raise ValueError(f"--other: cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compare(
    builds: dict[str, ModuleType], pilco, repeats: int
) -> dict[str, float | dict[str, float]]:
    """Median forward and backward milliseconds of each build's rollout of ``pilco`` (called in
    turn, ``repeats`` times each) and the largest difference of their predicted covariances."""
    import safe_pilco.moments.fused_step as fused_step

    mean0, cov0 = pilco.propagated_initial_state()
    controller_moments = pilco.controller.moment_matcher()
    spec = fused_step.step_spec(controller_moments)
    if spec is None:
        raise SystemExit("ab_builds: the controller is not an RBF network (no fused rollout)")
    terms, amplitude, kind = spec(mean0)
    flat = fused_step._flatten(
        mean0,
        cov0,
        terms,
        amplitude,
        kind,
        pilco.model.posterior_terms(),
        pilco.features,
    )
    if flat is None:
        raise SystemExit("the fused rollout does not apply to this problem")
    _, args, dims = flat
    (mean, cov, cX, cil, clsf, cbeta, amp, gX, gil, glsf, gbeta, inv_k) = args
    code = fused_step._SQUASH_CODES[kind]
    inv_k = mean.new_empty(0) if inv_k is None else inv_k

    head = (mean, cov, cX, cil, clsf, cbeta, amp, code, gX, gil, glsf, gbeta, inv_k)
    feature_args: dict[str, tuple] = {}
    for name, module in builds.items():  # warm-up, and which signature the build has
        try:
            module.pilco_rollout_forward(*head, pilco.horizon, *dims, False, False, False)
            feature_args[name] = tuple(dims)
        except TypeError:  # a build from before the features: no feature arguments
            if any(dims):
                raise SystemExit(f"--other: the {name} build takes no state features") from None
            feature_args[name] = ()

    def forward(name: str, module: ModuleType):
        return module.pilco_rollout_forward(
            *head, pilco.horizon, *feature_args[name], True, True, False
        )

    times: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in builds}
    covs = {}
    for _ in range(repeats):
        for name, module in builds.items():
            t0 = time.perf_counter()
            means_t, covs_t, _, state = forward(name, module)
            t1 = time.perf_counter()
            module.pilco_rollout_backward(
                state, cX, cil, clsf, cbeta, amp, code, gX, gil, glsf, gbeta, means_t, covs_t,
                True, False,
            )  # fmt: skip
            times[name][0].append(1e3 * (t1 - t0))
            times[name][1].append(1e3 * (time.perf_counter() - t1))
            covs[name] = covs_t

    def median(values: list[float]) -> float:
        return sorted(values)[len(values) // 2]

    a, b = list(builds)
    row: dict[str, float | dict[str, float]] = {
        name: {"forward_ms": median(f), "backward_ms": median(g)} for name, (f, g) in times.items()
    }
    row["max_abs_cov_difference"] = float((covs[a] - covs[b]).abs().max())
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--other", type=Path, required=True, help="another build: .so or folder")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--repeats", type=int, default=11)
    parser.add_argument("--features", default="none", choices=["none", "angle", "angles2"])
    parser.add_argument("--state-dim", type=int, default=4)
    parser.add_argument("--basis", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--restarts", type=int, default=1, help="a batch of R controllers")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "ab_builds.json"
    )
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats: expected a positive count, got {args.repeats}")
    if args.restarts < 1:
        parser.error(f"--restarts: expected a positive count, got {args.restarts}")
    import torch

    from safe_pilco.moments import fused

    try:
        other_path = find_build(args.other)
    except ValueError as exc:
        parser.error(str(exc))
    this = fused.load_fused()
    if this is None:
        raise SystemExit(f"this checkout's kernel is not available: {fused.unavailable_reason()}")
    if Path(this.__file__).resolve() == other_path.resolve():
        parser.error(f"--other: {other_path} is this checkout's own build")
    builds = {"this": this, "other": load_build(other_path)}
    for module in builds.values():
        module.set_kernel_isa("auto")
    torch.set_num_threads(args.threads)
    rows = []
    print(f"rollout forward + backward (ms), other = {other_path}")
    print(f"{'n':>6} {'this fwd':>9} {'this bwd':>9} {'other fwd':>10} {'other bwd':>10} "
          f"{'max|dcov|':>10}")  # fmt: skip
    for n in args.sizes:
        pilco = build_pilco(n, args.horizon, "exact", args.features, args.state_dim, args.basis)
        if args.restarts > 1:
            pilco.controller = pilco.controller.batched(
                args.restarts, torch.Generator().manual_seed(1)
            )
        row = {"n": n, **compare(builds, pilco, args.repeats)}
        rows.append(row)
        t, o = row["this"], row["other"]
        print(
            f"{n:>6} {t['forward_ms']:>9.1f} {t['backward_ms']:>9.1f} {o['forward_ms']:>10.1f} "
            f"{o['backward_ms']:>10.1f} {row['max_abs_cov_difference']:>10.1e}"
        )
    meta = {
        "this": str(Path(this.__file__).resolve()),
        "other": str(other_path.resolve()),
        "torch": torch.__version__,
        "threads": args.threads,
        "horizon": args.horizon,
        "features": args.features,
        "state_dim": args.state_dim,
        "basis": args.basis,
        "restarts": args.restarts,
        "repeats": args.repeats,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
