"""Tests of the shared pieces in envs/_common.py (integrator, canvas, base-env behaviour)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from safe_pilco_envs import CartPoleSwingUpEnv
from safe_pilco_envs._common import (
    Canvas,
    constraint_info,
    rk4_zoh,
    saturating_cost,
    zoh_discretize,
)

# a damped oscillator with input: exact ZOH solution via the matrix exponential
A_C = np.array([[0.0, 1.0], [-4.0, -0.3]])
B_C = np.array([[0.0], [1.0]])


def _linear(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return A_C @ x + B_C @ u


def test_zoh_discretize_double_integrator_closed_form() -> None:
    dt = 0.2
    a, b = zoh_discretize([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], dt)
    np.testing.assert_allclose(a, [[1.0, dt], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(b, [[dt * dt / 2.0], [dt]], atol=1e-15)


def test_rk4_zoh_matches_exact_linear_solution_with_fourth_order_convergence() -> None:
    dt = 0.5
    x0, u = np.array([1.0, -0.5]), np.array([0.7])
    a, b = zoh_discretize(A_C, B_C, dt)
    exact = a @ x0 + b @ u
    errors = [np.linalg.norm(rk4_zoh(_linear, x0, u, dt, n) - exact) for n in (8, 16, 32)]
    assert errors[-1] < 1e-8
    # halving the step divides the error by ~2^4 = 16 for a fourth-order method
    assert errors[0] / errors[1] > 12.0 and errors[1] / errors[2] > 12.0


def test_rk4_zoh_does_not_modify_input_and_can_stop_early() -> None:
    x0 = np.array([1.0, 0.0])
    out = rk4_zoh(_linear, x0, np.zeros(1), 1.0, 10)
    np.testing.assert_array_equal(x0, [1.0, 0.0])
    assert out is not x0
    calls: list[float] = []

    def stop(x: np.ndarray) -> bool:
        calls.append(float(x[0]))
        return len(calls) == 3

    early = rk4_zoh(_linear, x0, np.zeros(1), 1.0, 10, stop=stop)
    np.testing.assert_allclose(early, rk4_zoh(_linear, x0, np.zeros(1), 0.3, 3), atol=1e-15)
    with pytest.raises(ValueError):
        rk4_zoh(_linear, x0, np.zeros(1), 1.0, 0)


def test_saturating_cost() -> None:
    assert saturating_cost(0.0, 0.25) == 0.0
    assert saturating_cost(0.25**2, 0.25) == pytest.approx(1.0 - np.exp(-0.5))
    assert saturating_cost(1e6, 0.25) == pytest.approx(1.0)


def test_constraint_info_sign_convention_and_fresh_copies() -> None:
    g = np.array([-1.0, 0.0])
    info = constraint_info(g)
    assert info["violation"] is False  # g = 0 is on the boundary: safe
    assert info["constraint_values"].dtype == np.float64
    assert info["constraint_values"] is not g
    assert constraint_info([-1.0, 1e-9])["violation"] is True


def test_canvas_draws_where_expected() -> None:
    canvas = Canvas(100, 50, x_range=(0.0, 10.0), y_center=2.5)  # 10 px per metre
    assert canvas.to_px(0.0, 5.0) == (0.0, 0.0)
    canvas.circle((5.0, 2.5), 1.0, (255, 0, 0))
    canvas.line((0.0, 0.5), (10.0, 0.5), (0, 0, 255), 3)
    canvas.rect(8.0, 4.0, 9.0, 5.0, (0, 255, 0))
    canvas.circle((50.0, 50.0), 1.0, (1, 2, 3))  # off-canvas: silently ignored
    img = canvas.image()
    assert img.shape == (50, 100, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[25, 50], [255, 0, 0])  # centre of the disc
    np.testing.assert_array_equal(img[25, 62], [255, 255, 255])  # outside the disc
    np.testing.assert_array_equal(img[45, 3], [0, 0, 255])  # on the line (row 45 = y 0.5)
    np.testing.assert_array_equal(img[5, 85], [0, 255, 0])  # inside the rectangle
    img[:] = 0
    assert canvas.pixels.max() == 255  # image() returns a copy


# ---- base-environment behaviour (exercised through the cart-pole) ---------------------------
def test_actions_are_clipped_to_the_box() -> None:
    env = CartPoleSwingUpEnv(obs_noise_std=0.0)
    env.reset(seed=3)
    obs_big, r_big, *_, info_big = env.step(np.array([1e3]))
    env.reset(seed=3)
    obs_max, r_max, *_, _info_max = env.step(np.array([10.0]))
    np.testing.assert_array_equal(obs_big, obs_max)
    assert r_big == r_max
    np.testing.assert_array_equal(info_big["applied_action"], [10.0])
    assert env.clip_action(-55.0)[0] == -10.0
    assert env.clip_action([3.0])[0] == 3.0


def test_invalid_actions_raise() -> None:
    env = CartPoleSwingUpEnv()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(1))
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError):
        env.step(np.zeros(2))


def test_reset_options_state_and_measurement_noise() -> None:
    x0 = [0.1, 0.2, 0.3, 0.4]
    env = CartPoleSwingUpEnv(obs_noise_std=0.0)
    obs, info = env.reset(seed=0, options={"state": x0})
    np.testing.assert_array_equal(obs, x0)
    np.testing.assert_array_equal(info["state"], x0)
    np.testing.assert_array_equal(env.state, x0)

    noisy = CartPoleSwingUpEnv(obs_noise_std=0.01)
    errors = []
    for seed in range(200):
        obs, info = noisy.reset(seed=seed, options={"state": x0})
        errors.append(obs - info["state"])
    np.testing.assert_array_equal(info["state"], x0)  # the true state is noise-free
    assert np.std(errors) == pytest.approx(0.01, rel=0.15)


def test_initial_state_distribution() -> None:
    env = CartPoleSwingUpEnv(init_std=0.1)
    starts = np.array([env.reset(seed=s)[1]["state"] for s in range(400)])
    np.testing.assert_allclose(starts.mean(axis=0), 0.0, atol=0.03)
    np.testing.assert_allclose(starts.std(axis=0), 0.1, rtol=0.15)


def test_render_mode_handling() -> None:
    with pytest.raises(ValueError):
        CartPoleSwingUpEnv(render_mode="human")
    env = CartPoleSwingUpEnv()
    env.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert env.render() is None
    assert caught
