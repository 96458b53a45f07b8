"""The run directories the figure tests draw from: small real runs of the learning loop.

One session fixture runs the loop briefly on four cheap configurations (linear cars with and
without Safe-PILCO, obstacle avoidance, mountain car), shared by every figure test; another runs
a real small sweep with two methods (``safe-pilco sweep linear-cars --seeds 0-1 --grid
safety.enabled=true,false`` with the small settings: about 10 s).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest
import torch
from _figure_helpers import SMALL


@pytest.fixture(scope="session")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Four finished runs in one folder: lc (Safe-PILCO), unsafe, obstacle, mc."""
    from safe_pilco.experiment.config import load_experiment
    from safe_pilco.experiment.loop import run_experiment

    root = tmp_path_factory.mktemp("runs")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    out = {}
    try:
        for key, name in [
            ("lc", "linear-cars"),
            ("unsafe", "linear-cars-unsafe"),
            ("obstacle", "obstacle-avoidance"),
            ("mc", "mountain-car"),
        ]:
            out[key] = root / f"{name}-seed0"
            run_experiment(load_experiment(name, SMALL), out[key], progress=lambda _m: None)
    finally:
        torch.set_num_threads(before)
    return out


#: The grid of the sweep fixture and the legend labels its groups must have, in grid order.
SWEEP_GRID = [("safety.enabled", ["true", "false"])]
SWEEP_LABELS = ["safety.enabled=true", "safety.enabled=false"]


@pytest.fixture(scope="session")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished sweep folder: linear cars × (Safe-PILCO, plain PILCO) × seeds 0 and 1."""
    from safe_pilco.sweep import run_sweep

    root = tmp_path_factory.mktemp("sweep") / "lc-sweep"
    small = [s for s in SMALL if not s.startswith("threads=")]
    result = run_sweep(
        "linear-cars",
        root,
        seeds=[0, 1],
        grid=SWEEP_GRID,
        overrides=small,
        workers=1,
        threads=1,
        say=lambda _m: None,
    )
    assert result.ok, result.rows
    return root
