"""Helpers of the sweep tests (imported as ``_sweep_helpers``; the test folders are not
packages): the cheapest experiment settings, a test environment, fake finished runs and sweeps."""

from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path

import numpy as np

from safe_pilco.experiment.config import load_experiment, to_toml
from safe_pilco.experiment.run_directory import metrics_csv
from safe_pilco.sweep import make_spec, member_dir

REPO = Path(__file__).resolve().parents[2]

# The cheapest linear-cars run: one random rollout and one learned episode of 5 steps.
TINY = [
    "horizon=5",
    "iterations=1",
    "random_rollouts=1",
    "model.maxiter=5",
    "model.restarts=1",
    "policy.maxiter=3",
    "policy.initial_restarts=1",
    "controller.num_basis=5",
]

# A test environment: linear cars that can sleep in every step (to make a run slow enough to be
# killed mid-way) or crash in its first step. Written to a folder on sys.path; members reach it
# through gymnasium's "module:env-id" form.
TEST_ENVS = textwrap.dedent(
    """
    import time

    import gymnasium as gym
    from safe_pilco_envs.linear_cars import LinearCarsEnv


    class TestCars(LinearCarsEnv):
        def __init__(self, step_sleep=0.0, crash=False, **kwargs):
            super().__init__(**kwargs)
            self.step_sleep, self.crash = step_sleep, crash

        def step(self, action):
            if self.crash:
                raise RuntimeError("boom: the test environment crashed")
            time.sleep(self.step_sleep)
            return super().step(action)


    if "SweepTest/Cars-v0" not in gym.registry:
        gym.register("SweepTest/Cars-v0", entry_point=TestCars, max_episode_steps=1000)
    """
)
TEST_ENV_ID = "sweep_test_envs:SweepTest/Cars-v0"


def quiet(_message: str) -> None:
    """A ``say`` that says nothing."""


def csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def fake_run(path: Path, config: dict, learned: list[tuple[int, float, int]]) -> None:
    """A finished run directory: one random episode, then ``(violations, return, success)``."""
    path.mkdir(parents=True)
    (path / "config.toml").write_text(to_toml(config))
    rows = [{"episode": 0, "kind": "random", "violations": 9, "realised_return": -50.0}]
    for i, (v, r, s) in enumerate(learned, start=1):
        rows.append(
            {
                "episode": i,
                "kind": "learned",
                "violations": v,
                "realised_return": r,
                "realised_cost": -r,
                "success": s,
            }
        )
    (path / "metrics.csv").write_text(metrics_csv(rows))
    (path / "checkpoint").mkdir()
    (path / "checkpoint" / "state.json").write_text(json.dumps({"iterations_done": len(rows)}))


def fake_sweep(tmp_path: Path) -> tuple[Path, dict[str, dict[str, list[float]]]]:
    """A sweep folder of finished fake runs: 2 thresholds × 4 seeds, one run unfinished."""
    grid = [("safety.threshold", ["0.05", "0.1"])]
    seeds = [0, 1, 2, 3]
    spec = make_spec("linear-cars", seeds, grid, ["iterations=2", "random_rollouts=1"])
    root = tmp_path / "sweep"
    root.mkdir()
    (root / "sweep.json").write_text(json.dumps(spec.to_json()))
    rng = np.random.default_rng(1)
    truth: dict[str, dict[str, list[float]]] = {}
    for m in spec.members():
        cfg = load_experiment("linear-cars", ["iterations=2", "random_rollouts=1", *m.overrides()])
        eps = m.params[0][1]
        if eps == "0.1" and m.seed == 3:
            # unfinished: config and metrics exist but the checkpoint is short
            fake_run(member_dir(root, m), cfg, [(1, 1.0, 1)])
            continue
        v = [int(x) for x in rng.integers(0, 5, size=2)]
        r = [float(x) for x in rng.normal(size=2)]
        s = [0, 0] if m.seed == 0 else [0, 1]  # seed 0 never succeeds
        fake_run(member_dir(root, m), cfg, list(zip(v, r, s, strict=True)))
        cell = truth.setdefault(eps, {"violations": [], "final_return": []})
        cell["violations"].append(sum(v))
        cell["final_return"].append(r[-1])
    return root, truth
