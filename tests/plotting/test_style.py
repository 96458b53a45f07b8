"""Shared axes helpers: the 2σ ellipse of a 2-D Gaussian."""

from __future__ import annotations

import numpy as np

from safe_pilco.plotting.style import ellipse


def test_two_sigma_ellipse_geometry() -> None:
    e = ellipse(np.array([1.0, 2.0]), np.array([[4.0, 0.0], [0.0, 1.0]]))
    assert e.center == (1.0, 2.0) and np.isclose(e.width, 8.0) and np.isclose(e.height, 4.0)
    assert np.isclose(np.cos(np.radians(e.angle)) ** 2, 1.0)  # major axis along x
    rot = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    e = ellipse(np.zeros(2), rot @ np.diag([9.0, 0.25]) @ rot.T)
    assert np.isclose(e.width, 12.0) and np.isclose(e.height, 2.0)
    assert np.isclose(np.tan(np.radians(e.angle)), np.tan(0.5))
