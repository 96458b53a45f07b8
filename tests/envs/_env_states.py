"""Random states for the physics checks, shared by test_env_contract.py and test_env_unicycle.py."""

from __future__ import annotations

import numpy as np


def random_unicycle_state(rng: np.random.Generator) -> np.ndarray:
    """A unicycle state (12,): the five rates normal, the contact point normal, roll and frame
    pitch uniform in [-1, 1] rad, heading, wheel and turntable angles uniform in [-π, π]."""
    z = np.zeros(12)
    z[:5] = rng.normal(size=5) * [1.0, 1.0, 3.0, 1.0, 5.0]
    z[5:7] = rng.normal(size=2)
    z[7], z[10] = rng.uniform(-1.0, 1.0, size=2)
    z[8], z[9], z[11] = rng.uniform(-np.pi, np.pi, size=3)
    return z
