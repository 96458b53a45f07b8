"""The ``Example:`` blocks of the safety package (and of the step model it uses) run as doctests.

Named ``test_safety_doctests.py`` rather than ``test_doctests.py``: the test folders are not
packages, so two test files of the same name in different folders would clash at collection.
"""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "safe_pilco.safety.probability",
    "safe_pilco.safety.constraints",
    "safe_pilco.safety.risk",
    "safe_pilco.safety.safe_pilco",
    "safe_pilco.safety.calibration",
    "safe_pilco.safety.halfspaces",
    "safe_pilco.safety.qp",
    "safe_pilco.safety.filter",
    "safe_pilco.safety.mpc",
    "safe_pilco.models.step_model",
]

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.mark.parametrize("name", MODULES)
def test_examples_run(name: str) -> None:
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
