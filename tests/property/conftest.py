"""Hypothesis settings for the property-based tests.

Profiles (``HYPOTHESIS_PROFILE`` selects one; ``default`` otherwise):

* ``default``: 200 examples per test, derandomized (the same cases on every run, so CI is
  deterministic), no deadline (timings on shared machines vary);
* ``slow``: 2000 random (not derandomized) examples per test, for a longer bug hunt:
  ``HYPOTHESIS_PROFILE=slow python -m pytest -q tests/property``.
"""

from __future__ import annotations

import os

import pytest
import torch
from hypothesis import HealthCheck, settings

#: Examples per test in the default profile (each public entry point gets at least this many).
DEFAULT_EXAMPLES = 200

settings.register_profile(
    "default",
    max_examples=DEFAULT_EXAMPLES,
    deadline=None,
    derandomize=True,
    print_blob=True,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.filter_too_much,
        HealthCheck.function_scoped_fixture,
    ],
)
settings.register_profile(
    "slow",
    max_examples=2000,
    deadline=None,
    derandomize=False,
    print_blob=True,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.filter_too_much,
        HealthCheck.function_scoped_fixture,
    ],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(autouse=True)
def _one_thread():
    """Property cases are tiny: one intra-op thread is faster and the result does not change."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
