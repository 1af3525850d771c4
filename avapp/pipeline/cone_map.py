"""Cone maps: where the cones of a course stand, in ``map``, as a plain CSV file; ``avapp map ...``.

The file (UTF-8 text, one cone a row; ``#`` starts a comment line)::

    # avapp cone map
    # frame: map
    id,x_m,y_m,var_x_m2,cov_xy_m2,var_y_m2,kind,observations
    0,1.400000,0.300000,1e-06,0,1e-06,cone,0
    1,1.400000,-0.300000,1e-06,0,1e-06,cone,0

- ``id``: an integer >= 0, unique in the file (a SLAM map numbers its cones as
  it finds them; an exported scenario in its order);
- ``x_m``, ``y_m``: the cone's centre on the floor in the ``map`` frame of
  REP 105 (x east, y north), m;
- ``var_x_m2``, ``cov_xy_m2``, ``var_y_m2``: its position covariance, m^2
  (a positive semi-definite 2x2: both variances >= 0 and
  ``cov_xy^2 <= var_x var_y``); 0, 0, 0 for a surveyed cone taken as exact;
- ``kind``: what it is, a lower-case word (``cone``; a colour such as
  ``orange``, ``blue``, ``yellow`` where perception tells them apart);
- ``observations``: how many times the car saw it while mapping (0 for a
  surveyed cone).

The header row is required, exactly as above; a comment ``# frame: NAME``
other than ``map`` is refused (the filter matches in ``map`` only). Any
other error (a missing or extra column, a number that is not finite, a
covariance that is not positive semi-definite, a duplicate id, more than
``MAX_CONES`` rows) is a ``MapFileError`` of one line naming the file and
the line; ``avapp map`` turns it into that line and exit code 2.

Commands (``avapp map --help``)::

    avapp map export SCENARIO|RUN --out FILE   # a scenario's cones, or the last map a run logged
    avapp map show FILE                        # counts, extent, uncertainty
    avapp map compare FILE REFERENCE           # error after association (REFERENCE: a map file or a scenario)

``compare`` pairs each cone of FILE with one of REFERENCE, nearest pairs
first, none farther apart than ``--max-distance`` (default 0.2 m, less
than half the 0.4 m spacing of the shipped tracks); it reports the median,
95th percentile and largest distance of the pairs, and the cones left
unpaired on either side (missing from FILE, extra in it).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import numpy as np
import numpy.typing as npt

from avapp.errors import AvappError, ConfigError
from avapp.messages import FRAME_MAP
from avapp.topics import TopicSpec

FloatArray = npt.NDArray[np.float64]

COLUMNS = ("id", "x_m", "y_m", "var_x_m2", "cov_xy_m2", "var_y_m2", "kind", "observations")
# The scenario format's limit (avapp/sim/scenario.py): a map holds what a course can.
MAX_CONES = 100_000
# Largest coordinate (m), as in the scenario format.
MAX_COORDINATE_M = 100_000.0
# Largest file read (bytes): 100,000 rows of ~100 characters, with room.
MAX_FILE_BYTES = 32 * 1024 * 1024
_KIND = re.compile(r"[a-z][a-z0-9_]{0,31}")
# Covariance a PSD check forgives (m^4), for values written with 6 significant digits.
_PSD_SLACK_M4 = 1e-15
DEFAULT_MATCH_DISTANCE_M = 0.2


class MapFileError(ConfigError):
    """A cone-map file that cannot be read; one line naming the file and the line."""


@dataclass(frozen=True, slots=True)
class MapCone:
    """One cone of a map (the file's row; the ``cone_map`` topic's item)."""

    id: int
    x_m: float
    y_m: float
    var_x_m2: float = 0.0
    cov_xy_m2: float = 0.0
    var_y_m2: float = 0.0
    kind: str = "cone"
    observations: int = 0


@dataclass(frozen=True, slots=True)
class ConeMapMessage:
    """The map the estimator holds: the file it loaded, or the one SLAM is building.

    ``source``: ``scenario`` (the course's own cones), ``file`` or ``slam``;
    ``tentative``: SLAM candidates not yet confirmed; ``retired``: mapped
    cones no longer matched where they should be seen (knocked or moved),
    left out of ``cones``.
    """

    stamp_s: float
    cones: tuple[MapCone, ...]
    source: str
    tentative: int = 0
    retired: int = 0
    frame_id: str = FRAME_MAP


CONE_MAP = TopicSpec(
    "cone_map",
    ConeMapMessage,
    5.0,
    "estimator",
    "the cone map the estimator matches against (known map, or the one SLAM builds), map frame",
)


@dataclass(frozen=True)
class ConeMap:
    """A cone map in memory; ``cones`` in file order."""

    cones: tuple[MapCone, ...]

    def __len__(self) -> int:
        return len(self.cones)

    @property
    def xy(self) -> FloatArray:
        """(N, 2) positions, m."""
        out: FloatArray = np.array([(c.x_m, c.y_m) for c in self.cones], dtype=np.float64).reshape(-1, 2)
        return out

    @property
    def cov(self) -> FloatArray:
        """(N, 2, 2) position covariances, m^2."""
        out: FloatArray = np.array(
            [((c.var_x_m2, c.cov_xy_m2), (c.cov_xy_m2, c.var_y_m2)) for c in self.cones], dtype=np.float64
        ).reshape(-1, 2, 2)
        return out

    @classmethod
    def from_xy(cls, xy: npt.ArrayLike, *, kind: str = "cone") -> ConeMap:
        """Surveyed cones (exact): ids in order, no covariance, no observations."""
        points = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return cls(tuple(MapCone(i, float(x), float(y), kind=kind) for i, (x, y) in enumerate(points)))


# -- the file -------------------------------------------------------------------


def format_map(cone_map: ConeMap, *, comments: Iterable[str] = ()) -> str:
    """The file's text (numbers written so that they read back exactly)."""
    out = io.StringIO()
    out.write("# avapp cone map (avapp/pipeline/cone_map.py describes the format)\n")
    out.write(f"# frame: {FRAME_MAP}\n")
    for line in comments:
        out.write(f"# {line}\n")
    out.write(",".join(COLUMNS) + "\n")
    for c in cone_map.cones:
        values = (c.x_m, c.y_m, c.var_x_m2, c.cov_xy_m2, c.var_y_m2)
        out.write(f"{c.id},{','.join(repr(float(v)) for v in values)},{c.kind},{c.observations}\n")
    return out.getvalue()


def save_map(path: str | os.PathLike[str], cone_map: ConeMap, *, comments: Iterable[str] = ()) -> None:
    """Write the map to ``path`` (through a temporary file, so a reader never sees half a map)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(format_map(cone_map, comments=comments), encoding="utf-8")
    os.replace(tmp, path)


def parse_map(text: str, *, source: str = "<map>") -> ConeMap:
    """The map in ``text``; ``MapFileError`` naming ``source`` and the line."""
    header_seen = False
    cones: list[MapCone] = []
    ids: set[int] = set()
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        where = f"{source}: line {number}"
        if not stripped:
            continue
        if stripped.startswith("#"):
            key, sep, value = stripped[1:].partition(":")
            if sep and key.strip() == "frame" and value.strip() != FRAME_MAP:
                raise MapFileError(f"{where}: frame {value.strip()!r}: a cone map is in {FRAME_MAP!r}")
            continue
        fields = next(csv.reader([stripped]))
        if not header_seen:
            if tuple(f.strip() for f in fields) != COLUMNS:
                raise MapFileError(f"{where}: expected the header {','.join(COLUMNS)}, got {_show(stripped)}")
            header_seen = True
            continue
        if len(fields) != len(COLUMNS):
            raise MapFileError(f"{where}: expected {len(COLUMNS)} columns, got {len(fields)}")
        if len(cones) >= MAX_CONES:
            raise MapFileError(f"{where}: more than MAX_CONES = {MAX_CONES} cones")
        cone = _row(fields, where)
        if cone.id in ids:
            raise MapFileError(f"{where}: id {cone.id} appears twice")
        ids.add(cone.id)
        cones.append(cone)
    if not header_seen:
        raise MapFileError(f"{source}: no header row {','.join(COLUMNS)} (not a cone map)")
    return ConeMap(tuple(cones))


def _row(fields: list[str], where: str) -> MapCone:
    text = [f.strip() for f in fields]
    try:
        cone_id = int(text[0])
    except ValueError:
        raise MapFileError(f"{where}: id: expected an integer, got {_show(text[0])}") from None
    if cone_id < 0:
        raise MapFileError(f"{where}: id: must be >= 0, got {cone_id}")
    values: list[float] = []
    for name, field in zip(COLUMNS[1:6], text[1:6], strict=True):
        try:
            value = float(field)
        except ValueError:
            raise MapFileError(f"{where}: {name}: expected a number, got {_show(field)}") from None
        if not math.isfinite(value):
            raise MapFileError(f"{where}: {name}: must be finite, got {field}")
        values.append(value)
    x, y, var_x, cov_xy, var_y = values
    if abs(x) > MAX_COORDINATE_M or abs(y) > MAX_COORDINATE_M:
        raise MapFileError(f"{where}: position ({x:g}, {y:g}) is not within +-{MAX_COORDINATE_M:g} m")
    if var_x < 0.0 or var_y < 0.0 or cov_xy * cov_xy > var_x * var_y + _PSD_SLACK_M4:
        raise MapFileError(
            f"{where}: covariance ({var_x:g}, {cov_xy:g}, {var_y:g}) is not positive semi-definite"
            " (variances >= 0, cov_xy^2 <= var_x var_y)"
        )
    if not _KIND.fullmatch(text[6]):
        raise MapFileError(f"{where}: kind: expected a lower-case word (e.g. cone, orange), got {_show(text[6])}")
    try:
        observations = int(text[7])
    except ValueError:
        raise MapFileError(f"{where}: observations: expected an integer, got {_show(text[7])}") from None
    if observations < 0:
        raise MapFileError(f"{where}: observations: must be >= 0, got {observations}")
    return MapCone(cone_id, x, y, var_x, cov_xy, var_y, text[6], observations)


def load_map(path: str | os.PathLike[str]) -> ConeMap:
    """The map in the file ``path``; ``MapFileError`` (one line) when it cannot be read."""
    source = str(path)
    try:
        size = os.path.getsize(path)
        if size > MAX_FILE_BYTES:
            raise MapFileError(f"{source}: {size} bytes, more than a cone map holds ({MAX_FILE_BYTES} bytes)")
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise MapFileError(f"{source}: no such file") from None
    except IsADirectoryError:
        raise MapFileError(f"{source}: is a directory, not a cone map") from None
    except UnicodeDecodeError:
        raise MapFileError(f"{source}: not UTF-8 text (not a cone map)") from None
    except OSError as error:
        raise MapFileError(f"{source}: {error.strerror or error}") from None
    return parse_map(text, source=source)


def _show(text: str) -> str:
    return repr(text) if len(text) <= 40 else repr(text[:37] + "...")


# -- comparing maps ---------------------------------------------------------------


@dataclass(frozen=True)
class MapComparison:
    """Cones of a map paired with a reference's, nearest pairs first."""

    pairs: tuple[tuple[int, int], ...]  # (index in the map, index in the reference)
    errors_m: FloatArray  # the distance of each pair
    missing: int  # reference cones left unpaired
    extra: int  # map cones left unpaired

    @property
    def median_m(self) -> float:
        return float(np.median(self.errors_m)) if len(self.errors_m) else math.nan

    @property
    def p95_m(self) -> float:
        return float(np.percentile(self.errors_m, 95)) if len(self.errors_m) else math.nan

    @property
    def max_m(self) -> float:
        return float(np.max(self.errors_m)) if len(self.errors_m) else math.nan


def compare_maps(
    map_xy: npt.ArrayLike, reference_xy: npt.ArrayLike, *, max_distance_m: float = DEFAULT_MATCH_DISTANCE_M
) -> MapComparison:
    """Pair each map cone with at most one reference cone: nearest pairs first, none beyond ``max_distance_m``."""
    a = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(reference_xy, dtype=np.float64).reshape(-1, 2)
    candidates: list[tuple[float, int, int]] = []
    for i, point in enumerate(a):
        dist = np.hypot(b[:, 0] - point[0], b[:, 1] - point[1])
        candidates += [(float(dist[j]), i, int(j)) for j in np.flatnonzero(dist <= max_distance_m)]
    candidates.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs: list[tuple[int, int]] = []
    errors: list[float] = []
    for d, i, j in candidates:  # nearest pairs first
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j))
        errors.append(d)
    return MapComparison(tuple(pairs), np.array(errors, dtype=np.float64), len(b) - len(pairs), len(a) - len(pairs))


# -- where maps come from ---------------------------------------------------------


def map_of_scenario(name: str) -> ConeMap:
    """A scenario's cones (by name or file) as a surveyed map; ``ScenarioError`` for a bad one."""
    from avapp.sim.scenario import load_scenario

    return ConeMap.from_xy(load_scenario(name).cones_xy)


def last_logged_map(run_dir: str | os.PathLike[str]) -> ConeMap:
    """The last ``cone_map`` message of a run's log (``RUN/log.mcap`` and its rotated files)."""
    from avapp.runlog import read_messages, run_log_segments

    log = Path(run_dir) / "log.mcap"
    last: ConeMapMessage | None = None
    for segment in run_log_segments(log):
        for m in read_messages(segment, [CONE_MAP.name]):
            last = m.message
    if last is None:
        raise MapFileError(f'{run_dir}: the run logged no {CONE_MAP.name} (not run with sim.estimator = "ekf"?)')
    return ConeMap(last.cones)


def map_from(source: str) -> ConeMap:
    """A map from a map file, a run directory (its last logged map) or a scenario name or file."""
    path = Path(source)
    if path.is_dir():
        return last_logged_map(path)
    if path.suffix.lower() == ".csv":
        return load_map(path)
    return map_of_scenario(source)


# -- avapp map ----------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avapp map", description="cone maps: export, show, compare (map frame, CSV)")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    export = commands.add_parser("export", help="write a scenario's cones, or the last map a run logged, to FILE")
    export.add_argument("source", metavar="SCENARIO|RUN", help="a scenario name or file, or a run directory")
    export.add_argument("--out", required=True, type=Path, metavar="FILE", help="the map file to write (CSV)")
    show = commands.add_parser("show", help="counts, extent and uncertainty of a map")
    show.add_argument("file", metavar="FILE", help="a map file, a run directory or a scenario")
    compare = commands.add_parser("compare", help="the error of a map against a reference, after association")
    compare.add_argument("file", metavar="FILE", help="the map to judge: a map file, a run directory or a scenario")
    compare.add_argument("reference", metavar="REFERENCE", help="the reference: a map file or a scenario")
    compare.add_argument(
        "--max-distance",
        type=float,
        default=DEFAULT_MATCH_DISTANCE_M,
        metavar="M",
        help=f"no pair farther apart than this (m, default {DEFAULT_MATCH_DISTANCE_M})",
    )
    return parser


def describe(cone_map: ConeMap) -> list[str]:
    """The lines ``avapp map show`` prints."""
    lines = [f"cones: {len(cone_map)}"]
    if not len(cone_map):
        return lines
    kinds: dict[str, int] = {}
    for c in cone_map.cones:
        kinds[c.kind] = kinds.get(c.kind, 0) + 1
    lines.append("kinds: " + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())))
    xy = cone_map.xy
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    lines.append(
        f"extent: x {lo[0]:.3f} .. {hi[0]:.3f} m, y {lo[1]:.3f} .. {hi[1]:.3f} m "
        f"({hi[0] - lo[0]:.3f} x {hi[1] - lo[1]:.3f} m), frame {FRAME_MAP}"
    )
    cov = cone_map.cov
    std = np.sqrt(np.maximum(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]), 0.0))
    lines.append(f"position std: median {np.median(std) * 1000:.1f} mm, max {np.max(std) * 1000:.1f} mm")
    obs = np.array([c.observations for c in cone_map.cones])
    lines.append(f"observations: median {np.median(obs):g}, min {obs.min()}, max {obs.max()}")
    return lines


def main(argv: Sequence[str]) -> int:
    """``avapp map export|show|compare``; a bad file or option: one line, exit 2."""
    try:
        args = _parser().parse_args(list(argv))
        if args.command == "export":
            cone_map = map_from(args.source)
            save_map(args.out, cone_map, comments=[f"from {args.source}"])
            print(f"{args.out}: {len(cone_map)} cones from {args.source}")
        elif args.command == "show":
            for line in describe(map_from(args.file)):
                print(line)
        else:
            if not args.max_distance > 0.0 or not math.isfinite(args.max_distance):
                raise ConfigError(f"--max-distance: must be a finite number > 0, got {args.max_distance}")
            result = compare_maps(map_from(args.file).xy, map_from(args.reference).xy, max_distance_m=args.max_distance)
            print(
                f"paired {len(result.pairs)}, missing {result.missing}, extra {result.extra}; error median "
                f"{result.median_m * 1000:.1f} mm, p95 {result.p95_m * 1000:.1f} mm, max {result.max_m * 1000:.1f} mm"
            )
    except AvappError as error:
        print(f"avapp map: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"avapp map: {error.filename or ''}: {error.strerror or error}", file=sys.stderr)
        return 2
    return 0
