"""Constraints as half-spaces: supporting half-spaces of ellipsoids, the faces of boxes."""

from __future__ import annotations

import math

import numpy as np
import torch

from safe_pilco.safety.constraints import BoxConstraint, EllipsoidObstacle
from safe_pilco.safety.halfspaces import linearize_constraint, num_halfspaces


def test_supporting_halfspace_of_an_ellipse_excludes_the_whole_obstacle() -> None:
    rng = np.random.default_rng(0)
    shape = np.array([[2.0, 0.5], [0.5, 1.0]])
    obstacle = EllipsoidObstacle([1.0, -1.0], shape, dims=[1, 3])
    inside = rng.uniform(-3, 3, size=(20000, 4))
    inside = inside[obstacle.value(torch.as_tensor(inside)).numpy() > 0]
    assert len(inside) > 100
    for _ in range(10):
        point = rng.uniform(-4, 4, size=4)
        A, b = linearize_constraint(obstacle, point)
        assert A.shape == (1, 4) and num_halfspaces(obstacle) == 1
        assert np.all(inside @ A[0] > b[0])  # every obstacle point is on the unsafe side
        # the half-space touches the ellipse at the radial point: g = 0 there
        c = obstacle.center.numpy()
        d = point[[1, 3]] - c
        touch = point.copy()
        touch[[1, 3]] = c + d / math.sqrt(d @ shape @ d)
        assert abs(A[0] @ touch - b[0]) < 1e-9
        assert abs(float(obstacle.value(torch.as_tensor(touch)))) < 1e-9


def test_boxes_become_faces() -> None:
    limits = BoxConstraint([-1.0, -math.inf], [2.0, 3.0], dims=[0, 2])
    A, b = linearize_constraint(limits, np.zeros(3))
    assert num_halfspaces(limits) == 4 and A.shape == (4, 3)
    x = np.array([1.9, 5.0, 2.9])
    assert np.all(A @ x <= b)  # inside the box
    assert not np.all(A @ np.array([2.1, 0.0, 0.0]) <= b)
    keep_out = BoxConstraint([-1.0, -1.0], [1.0, 1.0], dims=[0, 1], safe_inside=False)
    A, b = linearize_constraint(keep_out, np.array([0.8, 0.1]))  # nearest exit: x_0 >= 1
    np.testing.assert_array_equal(A, [[-1.0, 0.0]])
    np.testing.assert_array_equal(b, [-1.0])
