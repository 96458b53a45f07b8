"""The long-term prediction figure: the predicted band and the realised states."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _figure_helpers import assert_saved, by_gid, learned

from safe_pilco.experiment.run_directory import load_npz
from safe_pilco.plotting import long_term_prediction


@pytest.mark.parametrize("key", ["lc", "mc"])
def test_prediction_draws_the_predicted_band_and_the_realised_states(
    runs: dict[str, Path], tmp_path: Path, key: str
) -> None:
    run = runs[key]
    last = learned(run)[-1]
    arrays = load_npz(run / "episodes" / f"{last:03d}.npz")
    result = long_term_prediction(run)
    (label,) = result.data["groups"]
    data = result.data["per_group"][label]
    assert data["episode"] == last - 2 + 1  # SMALL: 2 random rollouts; the learned number
    assert long_term_prediction(run, data["episode"]).data["per_group"][label]["episode"] == 2
    for d in range(arrays["states"].shape[1]):
        np.testing.assert_allclose(
            by_gid(result, f"mean[{label}]{d}").get_ydata(), arrays["predicted_means"][:, d]
        )
        np.testing.assert_allclose(
            by_gid(result, f"realised[{label}]{d}").get_ydata(), arrays["states"][:, d]
        )
    np.testing.assert_allclose(
        data["std"] ** 2, np.diagonal(arrays["predicted_covs"], axis1=1, axis2=2)
    )
    if key == "mc":
        assert_saved(result, tmp_path, "prediction")
