"""Every docstring example of the package runs as a doctest, and the core modules keep them.

Each module of ``safe_pilco`` (and of the environments' package ``safe_pilco_envs``), found by
walking the packages, has its doctests collected with :class:`doctest.DocTestFinder` and run; a
failing example fails the test of its module with doctest's report. The core modules (models,
moment algebra, policies, transforms, linear algebra) must in addition give every public function
and class an ``Example:`` section with at least one ``>>>`` line, and every public method or
property a docstring, so that the requirement cannot rot silently.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil
from collections.abc import Iterator
from types import ModuleType

import pytest
import safe_pilco_envs

import safe_pilco
from safe_pilco import settings

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(autouse=True)
def _keep_the_kernel_setting() -> Iterator[None]:
    """Examples may set the process-wide kernel setting (safe_pilco.settings); restore it."""
    before = settings.set_kernel(None)
    settings.set_kernel(before)
    yield
    settings.set_kernel(before)


def _walk(package: ModuleType) -> list[str]:
    names = [package.__name__]
    names += [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
    return sorted(names)


ALL_MODULES = _walk(safe_pilco) + _walk(safe_pilco_envs)

#: Modules without public API of their own: the packages' ``__init__`` files only re-export.
NO_PUBLIC_API = [
    "safe_pilco",
    "safe_pilco.experiment",
    "safe_pilco.models",
    "safe_pilco.moments",
    "safe_pilco.plotting",
    "safe_pilco.plotting.figures",
    "safe_pilco.policy",
    "safe_pilco.safety",
    "safe_pilco.sweep",
]

#: Modules with public API whose ``Example:`` blocks are not written yet (issue 22, in progress):
#: their examples that exist still run (:func:`test_the_examples_run`), but the completeness
#: checks skip them until each one is done and removed from this list.
EXAMPLES_PENDING = [
    "safe_pilco._validation",
    "safe_pilco.cli",
    "safe_pilco.demo",
    "safe_pilco.plotting.figures.calibration",
    "safe_pilco.plotting.figures.learning_curves",
    "safe_pilco.plotting.figures.model_check",
    "safe_pilco.plotting.figures.prediction",
    "safe_pilco.plotting.figures.rejections",
    "safe_pilco.plotting.figures.safety_performance",
    "safe_pilco.plotting.figures.trajectories",
    "safe_pilco.plotting.registry",
    "safe_pilco.plotting.runs",
    "safe_pilco.plotting.script",
    "safe_pilco.plotting.style",
    "safe_pilco_envs",
    "safe_pilco_envs._common",
    "safe_pilco_envs.swimmer",
    "safe_pilco_envs.wrappers",
]

#: The modules whose public functions and classes must each carry an ``Example:`` block (and
#: whose public methods a docstring): every module of both packages but the two lists above.
CORE_MODULES = [m for m in ALL_MODULES if m not in NO_PUBLIC_API and m not in EXAMPLES_PENDING]


def _run_doctests(module: ModuleType) -> tuple[int, int, str]:
    """``(failed, attempted, report)`` of the doctests found in ``module``."""
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    report: list[str] = []
    for test in finder.find(module):
        runner.run(test, out=report.append)
    return runner.failures, runner.tries, "".join(report)


def _public_objects(module: ModuleType) -> Iterator[tuple[str, object]]:
    """The public functions and classes defined in ``module`` (not imported into it)."""
    names = getattr(module, "__all__", None) or [n for n in vars(module) if not n.startswith("_")]
    for name in names:
        obj = getattr(module, name)
        if (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == module.__name__:
            yield name, obj


def _has_example(doc: str | None) -> bool:
    return doc is not None and "Example:" in doc and ">>>" in doc.split("Example:", 1)[1]


def test_the_walk_finds_the_package() -> None:
    assert set(NO_PUBLIC_API) | set(EXAMPLES_PENDING) <= set(ALL_MODULES)
    assert "safe_pilco.linalg" in CORE_MODULES and "safe_pilco.moments.se" in CORE_MODULES
    assert "safe_pilco.settings" in ALL_MODULES and "safe_pilco.safety.risk" in ALL_MODULES


@pytest.mark.parametrize("name", ALL_MODULES)
def test_the_examples_run(name: str) -> None:
    module = importlib.import_module(name)
    failed, attempted, report = _run_doctests(module)
    assert failed == 0, f"{failed} of {attempted} examples failed in {name}:\n{report}"


@pytest.mark.parametrize("name", CORE_MODULES)
def test_every_public_function_and_class_has_an_example(name: str) -> None:
    module = importlib.import_module(name)
    public = dict(_public_objects(module))
    assert public, f"{name}: no public functions or classes found"
    missing = sorted(n for n, obj in public.items() if not _has_example(obj.__doc__))
    assert not missing, f"{name}: no 'Example:' block with '>>>' in the docstring of {missing}"


@pytest.mark.parametrize("name", CORE_MODULES)
def test_every_public_method_has_a_docstring(name: str) -> None:
    module = importlib.import_module(name)
    missing = []
    for cls_name, cls in _public_objects(module):
        if not inspect.isclass(cls):
            continue
        for attr, raw in vars(cls).items():
            if attr.startswith("_"):
                continue
            if not isinstance(raw, (property, classmethod, staticmethod)) and not callable(raw):
                continue
            if not inspect.getdoc(getattr(cls, attr)):
                missing.append(f"{cls_name}.{attr}")
    assert not missing, f"{name}: public methods without a docstring: {missing}"


FAKE_MODULE = '''
def right():
    """Adds.

    Example:
        >>> 1 + 1
        2
    """


def wrong():
    """Adds wrongly.

    Example:
        >>> 1 + 1
        3
    """


def bare():
    """No example."""
'''


def test_the_checks_are_not_vacuous() -> None:
    """A missing example is reported, and a wrong example fails."""
    module = ModuleType("fake_module")
    exec(FAKE_MODULE, module.__dict__)
    found = {n: _has_example(obj.__doc__) for n, obj in _public_objects(module)}
    assert found == {"right": True, "wrong": True, "bare": False}
    failed, attempted, report = _run_doctests(module)
    assert (failed, attempted) == (1, 2)
    assert "fake_module.wrong" in report
