"""``avapp report RUN...``: the report's PNGs of one run, and of several overlaid."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from avapp.main import main
from avapp.plot import palette
from avapp.report import FIGURES, RunSeries, curve_bands
from tests.sim.conftest import RunSim


def _has_colour(path: Path, bgr: tuple[int, int, int], at_least: int = 200) -> bool:
    image = cv2.imread(str(path))
    assert image is not None, path
    return int(np.all(image == np.array(bgr, dtype=np.uint8), axis=2).sum()) >= at_least


def test_one_run_gets_every_figure_and_its_vetoes(
    run_sim: RunSim, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, run = run_sim("cone-track", duration_s=5.0, name="run")
    assert main(["report", str(run)]) == 0
    assert "figures:" in capsys.readouterr().out
    for name in FIGURES:
        image = cv2.imread(str(run / name))
        assert image is not None and image.shape[1] == 1400 and image.shape[0] > 300, name
    series = RunSeries.load(run)
    assert len(series.columns["t_s"]) == len(series.gate_state) > 400
    assert "disarmed" in series.vetoes  # the car starts disarmed until the driver arms it
    # The run's own colour draws its path, its CTE and its gate rows.
    for name in ("report_trajectory.png", "report_cte.png", "report_gate.png"):
        assert _has_colour(run / name, palette(0)), name


def test_the_six_curves_of_town02_are_shaded_right_then_left(run_sim: RunSim) -> None:
    _, run = run_sim("town02", name="town02")
    bands = curve_bands(RunSeries.load(run))
    assert [b.label for b in bands] == ["R", "R", "R", "L", "L", "L"]
    assert all(b.x1 - b.x0 > 1.0 for b in bands)


def test_several_runs_are_overlaid(run_sim: RunSim, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, a = run_sim("cone-track", duration_s=3.0, name="a")
    _, b = run_sim("cone-track", duration_s=3.0, overrides=("control.r2g.sliding.lookahead_m=0.5",), name="b")
    out = tmp_path / "cmp"
    assert main(["report", str(a), str(b), "--out", str(out), "--label", "L 0.25", "--label", "L 0.5"]) == 0
    for name in FIGURES:
        assert (out / name).is_file(), name
    # The second run's line is drawn over the first, which still shows where they part and in its legend entry.
    for name in ("report_trajectory.png", "report_cte.png", "report_speed.png", "report_steering.png"):
        assert _has_colour(out / name, palette(1)) and _has_colour(out / name, palette(0), at_least=40), name
    assert main(["report", str(a), str(b), "--label", "one"]) == 2
    assert "--label" in capsys.readouterr().err
