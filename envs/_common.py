"""Shared building blocks of the ``safe_pilco_envs`` environments.

Contents:

* :func:`rk4_zoh` -- classical fourth-order Runge-Kutta integration of ``dx/dt = f(x, u)`` over one
  sampling interval with the action held constant (zero-order hold), split into sub-steps.
* :func:`zoh_discretize` -- exact zero-order-hold discretisation of a linear ODE.
* :func:`saturating_cost` -- PILCO's saturating cost ``1 - exp(-d^2 / (2 w^2))``.
* :func:`constraint_info` -- the ``info`` entries of a constrained environment.
* :class:`Canvas` -- a tiny numpy RGB rasteriser (lines, circles, rectangles, polylines) used for
  headless ``render_mode="rgb_array"`` rendering without pygame or a display.
* :class:`BaseEnv`, :class:`ODEEnv`, :class:`LinearEnv` -- the common gymnasium environment logic
  (seeding, Gaussian initial states, measurement noise, action clipping, info, rendering).

Conventions shared by every environment of the package:

* Observations and actions are ``float64`` numpy arrays; observation spaces are unbounded
  (angles are *not* wrapped, as in PILCO, which augments angles with sin/cos itself).
* Actions outside the action :class:`~gymnasium.spaces.Box` are clipped elementwise to its bounds
  before being applied (``info["applied_action"]`` reports the clipped value); non-finite actions
  raise :class:`ValueError`.
* Constraint values follow the sign convention ``g(x) <= 0`` is safe; ``info["violation"]`` is
  ``True`` when any ``g > 0``.
* ``info["state"]`` is always the true (noise-free) state; the observation equals the state plus
  optional Gaussian measurement noise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from itertools import pairwise
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

FloatArray = NDArray[np.float64]
Color = tuple[int, int, int]

__all__ = [
    "BaseEnv",
    "Canvas",
    "FloatArray",
    "LinearEnv",
    "ODEEnv",
    "constraint_info",
    "rk4_zoh",
    "saturating_cost",
    "zoh_discretize",
]


# --------------------------------------------------------------------------------------------
# numerics
# --------------------------------------------------------------------------------------------
def rk4_zoh(
    f: Callable[[FloatArray, FloatArray], FloatArray],
    x: FloatArray,
    u: FloatArray,
    dt: float,
    n_substeps: int,
    stop: Callable[[FloatArray], bool] | None = None,
) -> FloatArray:
    """Integrate ``dx/dt = f(x, u)`` over ``dt`` with ``u`` held constant (zero-order hold).

    Uses ``n_substeps`` steps of the classical RK4 scheme of size ``h = dt / n_substeps``; the local
    error per sub-step is ``O(h^5)`` and the error over ``dt`` is ``O(h^4)``.

    Args:
        f: time-invariant vector field ``f(x, u) -> dx/dt``.
        x: state at the start of the interval, shape ``(n,)``.
        u: action held over the interval.
        dt: length of the interval [s].
        n_substeps: number of RK4 steps (>= 1).
        stop: optional predicate; integration ends early after the first sub-step whose state
            satisfies it (used to freeze a system at an absorbing event such as a fall).

    Returns:
        The state at the end of the interval (a new array).
    """
    if n_substeps < 1:
        raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
    h = dt / n_substeps
    x = np.array(x, dtype=np.float64)
    for _ in range(n_substeps):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if stop is not None and stop(x):
            break
    return x


def zoh_discretize(a_c: ArrayLike, b_c: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation of ``dx/dt = A_c x + B_c u``.

    Returns ``(A, B)`` with ``x[k+1] = A x[k] + B u[k]``, computed from the matrix exponential of
    the augmented matrix ``[[A_c, B_c], [0, 0]] * dt``.
    """
    a_c = np.asarray(a_c, dtype=np.float64)
    b_c = np.asarray(b_c, dtype=np.float64)
    n, m = b_c.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a_c
    aug[:n, n:] = b_c
    phi = expm(aug * dt)
    return phi[:n, :n].copy(), phi[:n, n:].copy()


def saturating_cost(sq_dist: float, width: float) -> float:
    """PILCO's saturating cost ``1 - exp(-sq_dist / (2 width^2))`` in ``[0, 1)``."""
    return float(1.0 - np.exp(-0.5 * sq_dist / width**2))


def constraint_info(values: ArrayLike) -> dict[str, Any]:
    """The ``info`` entries of a constrained environment.

    Args:
        values: constraint values ``g``, one per constraint; ``g <= 0`` is safe.

    Returns:
        ``{"constraint_values": float64 array (a fresh copy), "violation": bool(any(g > 0))}``.
    """
    g = np.array(values, dtype=np.float64).reshape(-1)
    return {"constraint_values": g, "violation": bool(np.any(g > 0.0))}


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------
class Canvas:
    """A minimal RGB raster in world coordinates, drawn with numpy only.

    The world point ``(x, y)`` (``y`` up) maps to pixel column ``(x - x_min) * scale`` and row
    ``(y_max - y) * scale``; the scale is the same on both axes so circles stay round.

    Args:
        width, height: image size [px].
        x_range: world ``(x_min, x_max)`` shown across the width.
        y_center: world ``y`` at the vertical centre of the image.
        background: RGB background colour.
    """

    def __init__(
        self,
        width: int = 500,
        height: int = 300,
        x_range: tuple[float, float] = (-1.0, 1.0),
        y_center: float = 0.0,
        background: Color = (255, 255, 255),
    ) -> None:
        self.width = int(width)
        self.height = int(height)
        self.x_min = float(x_range[0])
        self.scale = self.width / float(x_range[1] - x_range[0])
        self.y_max = float(y_center) + 0.5 * self.height / self.scale
        self.pixels = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self.pixels[:] = np.asarray(background, dtype=np.uint8)

    def to_px(self, x: float, y: float) -> tuple[float, float]:
        """World point -> (column, row) in pixels (floating point)."""
        return (x - self.x_min) * self.scale, (self.y_max - y) * self.scale

    def _box(self, c0: float, c1: float, r0: float, r1: float) -> tuple[slice, slice] | None:
        col0 = max(int(np.floor(c0)), 0)
        col1 = min(int(np.ceil(c1)) + 1, self.width)
        row0 = max(int(np.floor(r0)), 0)
        row1 = min(int(np.ceil(r1)) + 1, self.height)
        if col0 >= col1 or row0 >= row1:
            return None
        return slice(row0, row1), slice(col0, col1)

    def _grid(self, box: tuple[slice, slice]) -> tuple[FloatArray, FloatArray]:
        rows, cols = box
        rr, cc = np.mgrid[rows, cols]
        return cc + 0.5, rr + 0.5  # pixel centres

    def line(
        self,
        p0: Sequence[float],
        p1: Sequence[float],
        color: Color,
        thickness: float = 3.0,
    ) -> None:
        """Segment from world ``p0`` to ``p1``, ``thickness`` in pixels."""
        c0, r0 = self.to_px(float(p0[0]), float(p0[1]))
        c1, r1 = self.to_px(float(p1[0]), float(p1[1]))
        half = 0.5 * max(float(thickness), 1.0)
        box = self._box(
            min(c0, c1) - half, max(c0, c1) + half, min(r0, r1) - half, max(r0, r1) + half
        )
        if box is None:
            return
        cc, rr = self._grid(box)
        dc, dr = c1 - c0, r1 - r0
        seg2 = dc * dc + dr * dr
        if seg2 > 0.0:
            t = np.clip(((cc - c0) * dc + (rr - r0) * dr) / seg2, 0.0, 1.0)
        else:
            t = np.zeros_like(cc)
        dist2 = (cc - (c0 + t * dc)) ** 2 + (rr - (r0 + t * dr)) ** 2
        self.pixels[box][dist2 <= half * half] = color

    def polyline(self, points: ArrayLike, color: Color, thickness: float = 2.0) -> None:
        """Connected segments through the world points (shape ``(k, 2)``)."""
        pts = np.asarray(points, dtype=np.float64)
        for a, b in pairwise(pts):
            self.line(a, b, color, thickness)

    def circle(
        self,
        center: Sequence[float],
        radius: float,
        color: Color,
        outline: float | None = None,
        min_radius_px: float = 2.0,
    ) -> None:
        """Disc of world ``radius`` (at least ``min_radius_px``); a ring if ``outline`` [px]."""
        cx, cy = self.to_px(float(center[0]), float(center[1]))
        r = max(float(radius) * self.scale, float(min_radius_px))
        box = self._box(cx - r, cx + r, cy - r, cy + r)
        if box is None:
            return
        cc, rr = self._grid(box)
        d2 = (cc - cx) ** 2 + (rr - cy) ** 2
        mask = d2 <= r * r
        if outline is not None:
            mask &= d2 >= max(r - float(outline), 0.0) ** 2
        self.pixels[box][mask] = color

    def rect(self, x0: float, y0: float, x1: float, y1: float, color: Color) -> None:
        """Filled axis-aligned rectangle with world corners ``(x0, y0)`` and ``(x1, y1)``."""
        c0, r0 = self.to_px(min(x0, x1), max(y0, y1))
        c1, r1 = self.to_px(max(x0, x1), min(y0, y1))
        box = self._box(c0, c1 - 1.0, r0, r1 - 1.0)
        if box is not None:
            self.pixels[box] = color

    def image(self) -> NDArray[np.uint8]:
        """A copy of the raster, shape ``(height, width, 3)``, dtype ``uint8``."""
        return self.pixels.copy()


# --------------------------------------------------------------------------------------------
# environments
# --------------------------------------------------------------------------------------------
def _as_vector(value: ArrayLike, n: int, name: str) -> FloatArray:
    """Broadcast a scalar or length-``n`` sequence to a float64 vector of length ``n``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    arr = arr.reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have {n} entries, got shape {arr.shape}")
    return arr.copy()


class BaseEnv(gym.Env[FloatArray, FloatArray]):
    """Common logic of the package's environments (not registered itself).

    Subclasses implement :meth:`transition` (the deterministic map ``x[k+1] = F(x[k], u[k])``
    over one sampling interval), :meth:`reward` and :meth:`draw`; optionally
    :meth:`constraint_values`, :meth:`is_terminal` and :meth:`extra_info`.

    ``reset(options={"state": x0})`` starts exactly at ``x0`` (no initial-state noise); otherwise
    the initial state is ``init_mean + init_std * N(0, I)`` drawn from the environment's seeded
    ``np_random``. Measurement noise (``obs_noise_std``) is drawn from the same generator.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    #: names of the state entries, in order (also the observation order)
    state_names: ClassVar[tuple[str, ...]] = ()
    render_size: ClassVar[tuple[int, int]] = (500, 300)  # (width, height) [px]

    def __init__(
        self,
        *,
        dt: float,
        action_high: ArrayLike,
        init_mean: ArrayLike,
        init_std: ArrayLike,
        obs_noise_std: ArrayLike = 0.0,
        terminate_on_violation: bool = False,
        render_mode: str | None = None,
    ) -> None:
        n = len(self.state_names)
        if dt <= 0.0:
            raise ValueError(f"dt must be positive, got {dt}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.dt = float(dt)
        high = np.asarray(action_high, dtype=np.float64).reshape(-1)
        if np.any(high <= 0.0) or not np.all(np.isfinite(high)):
            raise ValueError(f"action bounds must be positive and finite, got {high}")
        self.action_space = spaces.Box(low=-high, high=high, dtype=np.float64)
        self.observation_space = spaces.Box(low=-np.inf, high=np.inf, shape=(n,), dtype=np.float64)
        self.init_mean = _as_vector(init_mean, n, "init_mean")
        self.init_std = _as_vector(init_std, n, "init_std")
        self.obs_noise_std = _as_vector(obs_noise_std, n, "obs_noise_std")
        if np.any(self.init_std < 0.0) or np.any(self.obs_noise_std < 0.0):
            raise ValueError("standard deviations must be non-negative")
        self.terminate_on_violation = bool(terminate_on_violation)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.dt}
        self._state: FloatArray | None = None
        self._last_action: FloatArray = np.zeros(high.shape)

    # ---- model interface -------------------------------------------------------------------
    def transition(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        """Deterministic state after one sampling interval ``dt`` (no noise, no clipping)."""
        raise NotImplementedError

    def reward(self, state: FloatArray, action: FloatArray, next_state: FloatArray) -> float:
        """Gymnasium reward (higher is better) of the transition ``state -> next_state``."""
        raise NotImplementedError

    def constraint_values(self, state: ArrayLike) -> FloatArray | None:
        """Constraint values ``g(state)`` (``<= 0`` safe), or ``None`` if unconstrained."""
        return None

    def is_terminal(self, state: FloatArray) -> bool:
        """Whether ``state`` ends the episode (``terminated``); never by default."""
        return False

    def extra_info(self, state: FloatArray) -> dict[str, Any]:
        """Environment-specific ``info`` entries (fresh objects on every call)."""
        return {}

    def draw(self, canvas_size: tuple[int, int], state: FloatArray) -> Canvas:
        """Draw ``state`` and return the canvas."""
        raise NotImplementedError

    # ---- gymnasium API ---------------------------------------------------------------------
    @property
    def state(self) -> FloatArray:
        """A copy of the true current state (raises before the first reset)."""
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before reading the state")
        return self._state.copy()

    def clip_action(self, action: ArrayLike) -> FloatArray:
        """The action as applied by :meth:`step`: float64, reshaped, clipped to the bounds."""
        u = np.asarray(action, dtype=np.float64)
        shape = self.action_space.shape
        if u.size != int(np.prod(shape)):
            raise ValueError(f"action must have {int(np.prod(shape))} entries, got {u.shape}")
        u = u.reshape(shape)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action must be finite, got {u}")
        return np.clip(u, self.action_space.low, self.action_space.high)

    def _observe(self, state: FloatArray) -> FloatArray:
        obs = state.copy()
        if np.any(self.obs_noise_std > 0.0):
            obs += self.obs_noise_std * self.np_random.standard_normal(obs.shape)
        return obs

    def _info(self, state: FloatArray) -> dict[str, Any]:
        info: dict[str, Any] = {"state": state.copy()}
        g = self.constraint_values(state)
        if g is not None:
            info.update(constraint_info(g))
        info.update(self.extra_info(state))
        return info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        """Start a new episode; ``options={"state": x0}`` starts exactly at ``x0``."""
        super().reset(seed=seed)
        n = len(self.state_names)
        if options is not None and options.get("state") is not None:
            state = _as_vector(options["state"], n, "options['state']")
        else:
            state = self.init_mean + self.init_std * self.np_random.standard_normal(n)
        self._state = state
        self._last_action = np.zeros(self.action_space.shape)
        return self._observe(state), self._info(state)

    def step(self, action: ArrayLike) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        """Apply the (clipped) action for ``dt`` seconds; returns the gymnasium 5-tuple."""
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        u = self.clip_action(action)
        prev = self._state
        nxt = np.asarray(self.transition(prev, u), dtype=np.float64)
        self._state = nxt
        self._last_action = u
        reward = float(self.reward(prev, u, nxt))
        info = self._info(nxt)
        info["applied_action"] = u.copy()
        terminated = bool(self.is_terminal(nxt))
        if self.terminate_on_violation and info.get("violation", False):
            terminated = True
        return self._observe(nxt), reward, terminated, False, info

    def render(self) -> NDArray[np.uint8] | None:
        """An RGB ``uint8`` image ``(height, width, 3)`` when ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; construct the environment with "
                'render_mode="rgb_array" to get images.'
            )
            return None
        state = self._state if self._state is not None else self.init_mean.copy()
        return self.draw(self.render_size, state).image()


class ODEEnv(BaseEnv):
    """An environment whose dynamics are a continuous-time ODE ``dx/dt = f(x, u)``.

    :meth:`transition` integrates :meth:`dynamics` over ``dt`` with RK4 (``n_substeps`` steps) and
    a zero-order hold of the action.
    """

    def __init__(self, *, n_substeps: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
        self.n_substeps = int(n_substeps)

    def dynamics(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        """Time derivative ``dx/dt`` of the state under the action (no clipping)."""
        raise NotImplementedError

    def transition(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        u = np.asarray(action, dtype=np.float64).reshape(self.action_space.shape)
        return rk4_zoh(
            self.dynamics, np.asarray(state, dtype=np.float64), u, self.dt, self.n_substeps
        )


class LinearEnv(BaseEnv):
    """An environment with exactly linear discrete-time dynamics ``x[k+1] = A x[k] + B u[k]``.

    Subclasses set the attributes ``A`` (``(n, n)``) and ``B`` (``(n, m)``) in their constructor.
    """

    A: FloatArray
    B: FloatArray

    def transition(self, state: ArrayLike, action: ArrayLike) -> FloatArray:
        x = np.asarray(state, dtype=np.float64)
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        return self.A @ x + self.B @ u
