"""Statistics the figures draw: quantiles over seeds and binomial confidence intervals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def nan_quantiles(values: np.ndarray, qs: Sequence[float]) -> list[np.ndarray]:
    """Quantiles over axis 0 ignoring NaN (NaN where a column has no value).

    Example:
        >>> import numpy as np
        >>> values = np.array([[1.0, np.nan, 5.0], [3.0, np.nan, np.nan]])  # (seeds, episodes)
        >>> median, = nan_quantiles(values, [0.5])
        >>> median.tolist()  # column 2 ignores its NaN; column 1 has no value at all
        [2.0, nan, 5.0]
    """
    out = [np.full(values.shape[1], np.nan) for _ in qs]
    has = ~np.all(np.isnan(values), axis=0)
    if has.any():
        for q, arr in zip(qs, out, strict=True):
            arr[has] = np.nanquantile(values[:, has], q, axis=0)
    return out


def wilson_interval(
    k: np.ndarray, n: np.ndarray, z: float = 1.959963984540054
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval (95 % for the default ``z``) of a binomial proportion ``k / n``.

    NaN where ``n = 0``. Well-behaved at ``k = 0`` and ``k = n``, unlike ``p ± z √(p(1-p)/n)``.

    Example:
        >>> import numpy as np
        >>> lo, hi = wilson_interval(np.array([0, 5]), np.array([10, 10]))
        >>> bool(lo[0] == 0.0), round(float(hi[0]), 4)  # z²/(n + z²) at k = 0
        (True, 0.2775)
        >>> bool(np.isclose(lo[1] + hi[1], 1.0))  # symmetric about 1/2 at k = n/2
        True
    """
    k, n = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        denom = 1.0 + z**2 / n
        centre = (p + z**2 / (2 * n)) / denom
        half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    lo, hi = centre - half, centre + half
    lo[n == 0], hi[n == 0] = np.nan, np.nan
    return np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
