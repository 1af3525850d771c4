"""Cone-map files: the round trip, every kind of bad file (one line, exit 2), comparing maps, ``avapp map``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avapp.main import main as avapp_main
from avapp.pipeline.cone_map import (
    COLUMNS,
    ConeMap,
    MapCone,
    MapFileError,
    compare_maps,
    format_map,
    load_map,
    main,
    parse_map,
    save_map,
)

HEADER = ",".join(COLUMNS)


def _map() -> ConeMap:
    return ConeMap(
        (
            MapCone(0, 1.4, 0.3, 1e-6, 0.0, 1e-6, "cone", 12),
            MapCone(7, -0.1234567890123, 4.7, 2.5e-5, -1e-6, 3e-5, "orange", 3),
            MapCone(3, 6.5, -0.3),
        )
    )


def test_a_map_reads_back_exactly_as_written(tmp_path: Path) -> None:
    path = tmp_path / "map.csv"
    save_map(path, _map(), comments=["a test"])
    text = path.read_text()
    assert text.splitlines()[1] == "# frame: map" and HEADER in text.splitlines()
    assert load_map(path) == _map()
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temporary file


def test_arrays_of_a_map() -> None:
    m = _map()
    assert m.xy.shape == (3, 2) and m.xy[1, 0] == -0.1234567890123
    assert m.cov.shape == (3, 2, 2) and m.cov[1, 0, 1] == m.cov[1, 1, 0] == -1e-6
    surveyed = ConeMap.from_xy([(1.0, 2.0), (3.0, 4.0)])
    assert [c.id for c in surveyed.cones] == [0, 1] and np.all(surveyed.cov == 0.0)


def test_comments_blank_lines_and_spaces_are_allowed() -> None:
    text = f"# a map\n\n{HEADER}\n  0, 1.0, 2.0, 0, 0, 0, cone, 0\n# more\n"
    assert parse_map(text).cones == (MapCone(0, 1.0, 2.0),)


@pytest.mark.parametrize(
    ("row", "why"),
    [
        ("0,1.0,2.0,0,0,0,cone", "expected 8 columns, got 7"),
        ("x,1.0,2.0,0,0,0,cone,0", "id: expected an integer, got 'x'"),
        ("-1,1.0,2.0,0,0,0,cone,0", "id: must be >= 0, got -1"),
        ("0,one,2.0,0,0,0,cone,0", "x_m: expected a number, got 'one'"),
        ("0,1.0,nan,0,0,0,cone,0", "y_m: must be finite, got nan"),
        ("0,1.0,inf,0,0,0,cone,0", "y_m: must be finite, got inf"),
        ("0,1e9,2.0,0,0,0,cone,0", "is not within +-100000 m"),
        ("0,1.0,2.0,-1e-6,0,1e-6,cone,0", "is not positive semi-definite"),
        ("0,1.0,2.0,1e-6,1e-5,1e-6,cone,0", "is not positive semi-definite"),
        ("0,1.0,2.0,0,0,0,Big Cone,0", "kind: expected a lower-case word"),
        ("0,1.0,2.0,0,0,0,cone,-2", "observations: must be >= 0, got -2"),
        ("0,1.0,2.0,0,0,0,cone,1.5", "observations: expected an integer, got '1.5'"),
    ],
)
def test_a_bad_row_is_named_by_file_and_line(row: str, why: str) -> None:
    with pytest.raises(MapFileError) as error:
        parse_map(f"# map\n{HEADER}\n{row}\n", source="m.csv")
    assert str(error.value).startswith("m.csv: line 3: ") and why in str(error.value)
    assert "\n" not in str(error.value)


def test_a_file_that_is_not_a_map() -> None:
    with pytest.raises(MapFileError, match=r"m.csv: line 1: expected the header id,x_m"):
        parse_map("x,y\n1,2\n", source="m.csv")
    with pytest.raises(MapFileError, match=r"m.csv: no header row"):
        parse_map("# only comments\n", source="m.csv")
    with pytest.raises(MapFileError, match=r"line 2: frame 'odom': a cone map is in 'map'"):
        parse_map(f"# cones\n# frame: odom\n{HEADER}\n", source="m.csv")
    with pytest.raises(MapFileError, match=r"line 4: id 0 appears twice"):
        parse_map(f"{HEADER}\n0,1,2,0,0,0,cone,0\n1,1,3,0,0,0,cone,0\n0,1,4,0,0,0,cone,0\n", source="m.csv")


def test_files_that_cannot_be_read(tmp_path: Path) -> None:
    with pytest.raises(MapFileError, match="no such file"):
        load_map(tmp_path / "missing.csv")
    with pytest.raises(MapFileError, match="is a directory"):
        load_map(tmp_path)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00 not text")
    with pytest.raises(MapFileError, match="not UTF-8 text"):
        load_map(binary)


def test_compare_pairs_nearest_first_and_counts_the_unpaired() -> None:
    reference = np.array([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)])
    # 1 cm, 2 cm and 4 cm off; the fourth cone missing; one extra far away.
    built = np.array([(0.01, 0.0), (1.0, -0.02), (2.04, 0.0), (9.0, 9.0)])
    result = compare_maps(built, reference)
    assert sorted(result.pairs) == [(0, 0), (1, 1), (2, 2)]
    assert result.missing == 1 and result.extra == 1
    assert result.median_m == pytest.approx(0.02)
    assert result.p95_m == pytest.approx(0.02 + 0.9 * 0.02)  # numpy's linear percentile of 0.01, 0.02, 0.04
    assert result.max_m == pytest.approx(0.04)
    # One built cone between two reference cones takes the nearer; none beyond the distance.
    assert compare_maps([(0.3, 0.0)], reference, max_distance_m=1.0).pairs == ((0, 0),)
    assert compare_maps([(0.5, 0.5)], reference, max_distance_m=0.2).pairs == ()


def test_avapp_map_export_show_compare(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "track.csv"
    assert avapp_main(["map", "export", "cone-track", "--out", str(out)]) == 0
    assert load_map(out).xy.shape == (102, 2)
    assert main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "cones: 102" in shown and "extent: x -1.500 .. 6.500 m, y -0.300 .. 4.700 m" in shown
    moved = ConeMap(tuple(MapCone(c.id, c.x_m + 0.003, c.y_m) for c in load_map(out).cones))
    save_map(tmp_path / "moved.csv", moved)
    assert main(["compare", str(tmp_path / "moved.csv"), "cone-track"]) == 0
    assert "paired 102, missing 0, extra 0; error median 3.0 mm, p95 3.0 mm" in capsys.readouterr().out


def test_avapp_map_gives_one_line_and_exit_2_for_what_it_cannot_use(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text(format_map(_map()).replace("6.5,", "nan,"))
    for argv in (
        ["show", str(bad)],
        ["show", str(tmp_path / "none.csv")],
        ["compare", str(bad), "cone-track"],
        ["compare", str(bad), "no-such-scenario"],
        ["show", str(tmp_path)],  # a directory without a run log's map
        ["export", "cone-track"],  # --out missing
        ["frobnicate"],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("avapp map: ") and err.count("\n") == 1, (argv, err)
