"""Figures keyed by what differs: a real sweep with two methods, drawn by every figure kind.

The sweep fixture is ``linear-cars --seeds 0-1 --grid safety.enabled=true,false`` (small
settings). Every figure must keep the two grid cells apart and name them as the grid does; the
``figures`` command must say what it cannot draw and exit 2 unless ``--partial``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from _figure_helpers import floats
from conftest import SWEEP_LABELS

from safe_pilco.cli import _summary, build_parser, main
from safe_pilco.experiment.run_directory import learned_episode, read_metrics
from safe_pilco.plotting import (
    FIGURES,
    find_runs,
    group_runs,
    learning_curves,
    long_term_prediction,
    model_check,
    rejections,
    risk_calibration,
    safety_performance,
    trajectories,
)

#: The sweep's member directories per grid label (seed 0 first), as the sweep names them.
MEMBERS = {
    "safety.enabled=true": ["safety.enabled-true_seed0", "safety.enabled-true_seed1"],
    "safety.enabled=false": ["safety.enabled-false_seed0", "safety.enabled-false_seed1"],
}


def _texts(result) -> str:
    """Every piece of text in the figure: titles, legends, labels."""
    from matplotlib.text import Text

    return "\n".join(t.get_text() for t in result.figure.findobj(Text))


def test_sweep_members_are_grouped_by_their_grid_values(sweep: Path) -> None:
    groups = group_runs(find_runs([sweep]))
    assert [g.label for g in groups] == SWEEP_LABELS
    assert [g.params for g in groups] == [
        (("safety.enabled", "true"),),
        (("safety.enabled", "false"),),
    ]
    for g in groups:
        assert [r.root.name for r in g.runs] == MEMBERS[g.label]
        assert {r.experiment.safety.enabled for r in g.runs} == {g.label.endswith("true")}
    assert {g.family for g in groups} == {"linear-cars"}
    assert [g.method for g in groups] == ["Safe-PILCO", "PILCO"]


def test_other_runs_are_grouped_by_the_keys_that_differ(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    groups = group_runs(list(runs.values()))
    by_family: dict[str, list[str]] = {}
    for g in groups:
        by_family.setdefault(g.family, []).append(g.label)
    assert by_family == {
        "linear-cars_vs_linear-cars-unsafe": [
            "linear-cars (Safe-PILCO)",
            "linear-cars-unsafe (PILCO)",
        ],
        "obstacle-avoidance": ["obstacle-avoidance"],
        "mountain-car": ["mountain-car"],
    }
    # same experiment name, one key changed: the label is that key, the seeds stay apart
    other = tmp_path / "lc-eps"
    shutil.copytree(runs["lc"], other)
    text = (other / "config.toml").read_text()
    (other / "config.toml").write_text(text.replace("threshold = 0.05", "threshold = 0.2"))
    pair = group_runs([runs["lc"], other])
    assert [g.label for g in pair] == ["safety.threshold=0.05", "safety.threshold=0.2"]
    assert [len(g.runs) for g in pair] == [1, 1]


def _labels_of(name: str, result) -> list[str]:
    """The group labels a figure says it drew."""
    if name == "rejections":
        return list(dict.fromkeys(r["group"] for r in result.data["per_run"]))
    if name == "safety_performance":
        return result.data["safe"] + result.data["unsafe"]
    return result.data["groups"]


DRAW = {
    "learning_curves": learning_curves,
    "prediction": long_term_prediction,
    "trajectories": trajectories,
    "calibration": risk_calibration,
    "rejections": rejections,
    "model_check": model_check,
    "safety_performance": safety_performance,
}


@pytest.mark.parametrize("name", FIGURES)
def test_every_figure_keeps_the_grid_cells_apart_and_names_them(sweep: Path, name: str) -> None:
    result = DRAW[name](find_runs([sweep]))
    text = _texts(result)
    expected = ["safety.enabled=true"] if name == "rejections" else SWEEP_LABELS
    assert _labels_of(name, result) == expected
    for label in SWEEP_LABELS:  # every group is named in the figure (rejections: as absent)
        assert label in text, (name, label)
    assert "seeds)" not in text.replace("median of 2 seeds)", "")  # no pooled "(N seeds)" group
    if name == "rejections":
        assert result.data["without"] == ["safety.enabled=false"]
        assert {r["run"].name for r in result.data["per_run"]} == set(MEMBERS[expected[0]])
    per_group = result.data.get("per_group", {})
    for label, data in per_group.items():
        if "run" in data:  # single-run figures draw the group's first seed, never another cell
            assert data["run"].name == MEMBERS[label][0]


def test_curves_are_the_metrics_of_their_own_cell(sweep: Path) -> None:
    result = learning_curves(find_runs([sweep]))
    violations = safety_performance(find_runs([sweep])).data["violations"]
    for label, members in MEMBERS.items():
        rows = [read_metrics(sweep / m) for m in members]
        data = result.data["per_group"][label]
        np.testing.assert_allclose(data["realised"], [floats(r, "realised_cost") for r in rows])
        np.testing.assert_allclose(violations[label], [floats(r, "violations") for r in rows])
        # x axis: learned episodes; the 2 random rollouts of SMALL are -1 and 0
        np.testing.assert_array_equal(data["episodes"], [-1, 0, 1, 2])


def test_figures_command_draws_every_kind_from_the_sweep(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["figures", str(sweep), "--out", str(tmp_path), "--format", "png", "--dpi", "30"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "linear-cars: 2 group(s): safety.enabled=true (2 seeds); safety.enabled=false" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"linear-cars_{f}.png" for f in FIGURES
    )


def test_figures_command_exits_2_with_the_reasons_unless_partial(
    runs: dict[str, Path], sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["--format", "png", "--dpi", "30"]
    assert main(["figures", str(runs["mc"]), "--out", str(tmp_path / "a"), *base]) == 2
    err = capsys.readouterr().err.splitlines()
    reasons = {line.split(" of ")[0].split()[-1]: line for line in err if "cannot draw" in line}
    assert set(reasons) == {"trajectories", "calibration", "rejections", "safety_performance"}
    assert "predicted_violation_prob" in reasons["calibration"]
    assert "safety.enabled = true" in reasons["safety_performance"]
    assert "--partial" in err[-1]
    assert (tmp_path / "a" / "mountain-car_learning_curves.png").is_file()  # the rest is drawn
    argv = ["figures", str(runs["mc"]), "--out", str(tmp_path / "b"), "--partial", *base]
    assert main(argv) == 0
    assert (tmp_path / "b" / "mountain-car_learning_curves.png").is_file()
    # only the safe half of the sweep: the comparison cannot be drawn, and says so
    safe = [str(sweep / m) for m in MEMBERS["safety.enabled=true"]]
    argv = ["figures", *safe, "--only", "safety_performance", "--out", str(tmp_path / "c"), *base]
    assert main(argv) == 2
    assert "safety.enabled = false" in capsys.readouterr().err
    assert main([*argv, "--partial"]) == 2  # nothing at all could be drawn


def test_figures_help_documents_partial(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["figures", "--help"])
    text = capsys.readouterr().out
    assert "--partial" in text and "exit status 2" in " ".join(text.split())


def test_learned_episode_numbering_is_one_rule_everywhere(
    sweep: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert learned_episode(5, 5) == 1 and learned_episode(4, 5) == 0
    np.testing.assert_array_equal(learned_episode(np.arange(3), 1), [0, 1, 2])
    with pytest.raises(ValueError, match="random_rollouts"):
        learned_episode(3, -1)
    rows = [{"episode": i, "kind": "random", "success": 0} for i in range(5)]
    rows += [
        {"episode": 5, "kind": "learned", "success": 0, "realised_cost": 3.0},
        {"episode": 6, "kind": "rejected", "success": 0},
        {"episode": 7, "kind": "learned", "success": 1, "realised_cost": 1.0},
    ]
    _summary(rows, Path("run"))
    # episode index 7 is the third learning iteration (the rejected one counts)
    assert "first success in learned episode 3" in capsys.readouterr().out
