"""Make ``safe_pilco_envs`` importable from the source tree when the package is not installed.

The repository folder ``envs/`` is installed as the package ``safe_pilco_envs``. Without an
install -- or with an editable install made while ``envs/`` had no ``__init__.py``, which
setuptools records as an (empty) namespace package -- load ``envs/__init__.py`` under that name,
so that its relative imports and the ``safe_pilco_envs.<module>:<Class>`` gymnasium entry points
resolve and the environments get registered.

Fixtures of the checks every environment must pass (test_env_contract.py runs them over its table
of environments): ``strict_check_env`` (gymnasium's ``check_env``, failing on any warning except
the documented recommendations), ``assert_seeding_reproducible`` and ``assert_render_ok``.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

_ENVS_DIR = Path(__file__).resolve().parents[2] / "envs"


def _ensure_safe_pilco_envs() -> None:
    try:
        module = importlib.import_module("safe_pilco_envs")
    except ImportError:
        module = None
    if module is not None and getattr(module, "__file__", None) is not None:
        return  # a real (installed or editable) package
    sys.modules.pop("safe_pilco_envs", None)
    spec = importlib.util.spec_from_file_location(
        "safe_pilco_envs",
        _ENVS_DIR / "__init__.py",
        submodule_search_locations=[str(_ENVS_DIR)],
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["safe_pilco_envs"] = module
    spec.loader.exec_module(module)


_ensure_safe_pilco_envs()


# --------------------------------------------------------------------------------------------
# shared helpers, exposed as fixtures
# --------------------------------------------------------------------------------------------

#: check_env warnings that are recommendations, not API violations, and are expected here:
#: physical (non-normalised) action bounds, unbounded state spaces (angles are not wrapped,
#: velocities unbounded), deliberately checking a wrapped env, and raw instances without a spec.
ALLOWED_CHECK_ENV_WARNINGS = (
    r"we recommend using a symmetric and normalized space",
    r"Box observation space (minimum|maximum) value is -?infinity",
    r"is different from the unwrapped version",
    r"Not able to test alternative render modes due to the environment not having a spec",
)


def _strict_check_env(env: gym.Env[Any, Any], **kwargs: Any) -> list[str]:
    """Run gymnasium's check_env; fail on any warning outside ALLOWED_CHECK_ENV_WARNINGS."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kwargs)
    messages = [str(w.message) for w in caught]
    unexpected = [
        m for m in messages if not any(re.search(p, m) for p in ALLOWED_CHECK_ENV_WARNINGS)
    ]
    assert not unexpected, f"unexpected check_env warnings: {unexpected}"
    return messages


def _assert_seeding_reproducible(env: gym.Env[Any, Any], n_steps: int = 5) -> None:
    """Same seed -> same observations (reset and steps); different seed -> different start."""

    def rollout(seed: int) -> list[np.ndarray]:
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(n_steps):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            out.append(obs)
            if terminated or truncated:
                break
        return out

    a, b = rollout(7), rollout(7)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.dtype == np.float64
        np.testing.assert_array_equal(x, y)
    c = rollout(8)
    assert not np.array_equal(a[0], c[0])


def _assert_render_ok(env: gym.Env[Any, Any]) -> np.ndarray:
    """render() gives a non-blank (H, W, 3) uint8 image (at least two colours, some drawing)."""
    env.reset(seed=0)
    env.step(env.action_space.sample())
    img = env.render()
    assert isinstance(img, np.ndarray)
    assert img.dtype == np.uint8
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 0 and img.shape[1] > 0
    background = img[0, 0]
    drawn = np.any(img != background, axis=2).mean()
    assert 0.002 < drawn < 0.98, f"image looks blank ({drawn:.4f} of pixels drawn)"
    return img


@pytest.fixture
def strict_check_env() -> Callable[..., list[str]]:
    return _strict_check_env


@pytest.fixture
def assert_seeding_reproducible() -> Callable[..., None]:
    return _assert_seeding_reproducible


@pytest.fixture
def assert_render_ok() -> Callable[..., np.ndarray]:
    return _assert_render_ok
