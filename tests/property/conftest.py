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
def _one_thread(single_thread):
    """Property cases are tiny: one intra-op thread is faster and the result does not change
    (the suite's ``single_thread`` fixture, applied to every property test)."""
    yield
