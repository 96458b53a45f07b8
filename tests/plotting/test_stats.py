"""The statistics the figures draw."""

from __future__ import annotations

import numpy as np

from safe_pilco.plotting import wilson_interval


def test_wilson_interval_matches_scipy() -> None:
    from scipy.stats import binomtest

    k, n = np.array([0, 3, 5, 10, 0]), np.array([10, 40, 10, 10, 0])
    lo, hi = wilson_interval(k, n)
    for i in range(4):
        ref = binomtest(int(k[i]), int(n[i])).proportion_ci(method="wilson")
        np.testing.assert_allclose([lo[i], hi[i]], [ref.low, ref.high], atol=1e-12)
    assert np.isnan(lo[4]) and np.isnan(hi[4])
