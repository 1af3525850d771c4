"""``avapp sweep``: the grid, the CSV, the plots, and the same CSV from a process pool and from Ray."""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path

import cv2
import pytest

from avapp.errors import ConfigError
from avapp.sim.platform import TRUTH_PERCEPTION
from avapp.sweep import GridKey, Progress, csv_text, main, parse_grid, plan, sweep

LOOKAHEAD = "control.r2g.sliding.lookahead_m"
GRID = [GridKey(LOOKAHEAD, ("0.25", "0.5"))]


def test_the_grid_is_every_combination_times_every_seed(tmp_path: Path) -> None:
    grid = [parse_grid(f"{LOOKAHEAD}=0.25, 0.5"), parse_grid("control.r2g.sliding.boundary_layer=0.4,0.8,1.2")]
    runs = plan("cone-track", grid, 2, tmp_path)
    assert len(runs) == 2 * 3 * 2
    assert [r.index for r in runs] == list(range(12))
    assert runs[0].values == ((LOOKAHEAD, "0.25"), ("control.r2g.sliding.boundary_layer", "0.4"))
    assert [r.seed for r in runs[:4]] == [0, 1, 0, 1]  # the seed varies fastest, then the last key
    assert runs[2].values[1][1] == "0.8"
    assert runs[5].name == "005-lookahead_m=0.25-boundary_layer=1.2-seed1"
    assert runs[0].all_overrides() == [f"{LOOKAHEAD}=0.25", "control.r2g.sliding.boundary_layer=0.4"]
    for bad in ("lookahead", f"{LOOKAHEAD}=", f"{LOOKAHEAD}=1,1"):
        with pytest.raises(ConfigError):
            parse_grid(bad)
    with pytest.raises(ConfigError, match="twice"):
        plan("cone-track", [grid[0], grid[0]], 1, tmp_path)


def test_a_bad_key_or_scenario_fails_before_any_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("no run may start")

    argv = ["--scenario", "cone-track", "--out", str(tmp_path), "--grid"]
    assert main([*argv, "control.r2g.sliding.no_such_key=1,2"], run_sweep=never) == 2  # type: ignore[arg-type]
    assert "no_such_key" in capsys.readouterr().err
    assert main([*argv, f"{LOOKAHEAD}=-1,2"], run_sweep=never) == 2  # type: ignore[arg-type]
    assert "lookahead_m" in capsys.readouterr().err
    assert main(["--scenario", "nowhere", "--out", str(tmp_path), "--grid", f"{LOOKAHEAD}=1"], run_sweep=never) == 2  # type: ignore[arg-type]
    err = capsys.readouterr().err
    assert "nowhere" in err and len(err.strip().splitlines()) == 1


def test_progress_shows_count_share_and_eta() -> None:
    stream = io.StringIO()
    progress = Progress(4, stream, width=8)
    progress.start_s -= 10.0  # 10 s ago
    progress.advance()
    line = stream.getvalue().strip()
    assert line.startswith("sweep [##------] 1/4  25 %")
    assert "elapsed 0:00:10" in line and "ETA 0:00:30" in line


@pytest.fixture(scope="module")
def pool_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("pool")
    runs = plan("cone-track", GRID, 1, out, duration_s=1.5, overrides=(TRUTH_PERCEPTION,))
    result = sweep(runs, GRID, out, jobs=2, progress=Progress(len(runs), io.StringIO()))
    return out, result.csv_path.read_text()


def test_the_pool_writes_one_row_per_run_and_the_plots(pool_sweep: tuple[Path, str]) -> None:
    out, text = pool_sweep
    lines = text.splitlines()
    assert lines[0].startswith(f"run,{LOOKAHEAD},seed,exit_code,success,")
    assert len(lines) == 3
    assert lines[1].startswith("0,0.25,0,0,") and lines[2].startswith("1,0.5,0,0,")
    header = lines[0].split(",")
    rows = [dict(zip(header, line.split(","), strict=True)) for line in lines[1:]]
    assert all(float(r["duration_s"]) == 1.5 and r["exit_reason"] == "duration" for r in rows)
    assert rows[0]["steer_cmd_rate_rms_radps"] != rows[1]["steer_cmd_rate_rms_radps"]  # the key took effect
    for row in rows:
        assert (out / row["dir"] / "summary.json").is_file()
    image = cv2.imread(str(out / "metrics_lookahead_m.png"))
    assert image is not None and image.shape[1] == 1400
    assert (out / "compare_lookahead_m" / "report_steering.png").is_file()


def test_a_second_pool_sweep_writes_the_same_csv(pool_sweep: tuple[Path, str], tmp_path: Path) -> None:
    _, text = pool_sweep
    runs = plan("cone-track", GRID, 1, tmp_path, duration_s=1.5, overrides=(TRUTH_PERCEPTION,))
    assert sweep(runs, GRID, tmp_path, jobs=1, plots=False).csv_path.read_text() == text


@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="ray is not installed (the optional extra: pip install 'avapp[ray]')",
)
def test_ray_on_a_local_cluster_writes_the_same_csv(pool_sweep: tuple[Path, str], tmp_path: Path) -> None:
    _, text = pool_sweep
    runs = plan("cone-track", GRID, 1, tmp_path, duration_s=1.5, overrides=(TRUTH_PERCEPTION,))
    stream = io.StringIO()
    result = sweep(runs, GRID, tmp_path, jobs=2, ray_address="local", progress=Progress(2, stream), plots=False)
    assert result.csv_path.read_text() == text
    assert "2/2 100 %" in stream.getvalue()


def test_csv_cells_are_exact() -> None:
    row = {"run": 0, LOOKAHEAD: "0.5", "seed": 1, "exit_code": 0, "cte_rms_m": 0.1 + 0.2, "success": True}
    text = csv_text([row], GRID)
    assert ",0.30000000000000004," in text and ",true," in text
