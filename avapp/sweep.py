"""``avapp sweep``: a parameter grid of simulator runs, on a local process pool or a Ray cluster.

    avapp sweep --scenario town02 --grid control.model3.sliding.lookahead_m=1,2,5 \\
        --grid control.model3.sliding.boundary_layer=0.2,0.4 [--seeds N] [--ray ADDRESS|local] --out DIR

Every combination of the ``--grid`` values (any ``--set`` key of the
config), times each seed 0..N-1, is one ``--sim --fast`` run: lock-step, so
its figures depend on the grid point and the seed only, never on which
worker ran it or when. The runs go to a ``concurrent.futures`` process pool
(``--jobs``, default the machine's cores) or, with ``--ray``, to Ray tasks
(``ray`` is the optional extra ``avapp[ray]``; ``--ray local`` starts a
cluster on this machine, an address joins an existing one whose nodes have
avapp installed and see ``--out``). A progress bar with the ETA goes to
stderr.

``DIR`` receives ``runs/<n>-<values>-seed<k>/`` (each a run directory),
``sweep.csv`` (one row per run, in grid order: the grid values, the seed,
the run's ``summary.json`` figures; byte-identical whichever executor ran
it), and the comparison plots: per grid key, ``metrics_<key>.png`` (CTE RMS,
CTE max, steering rate RMS against the key's values, one line per
combination of the other keys, seeds averaged) and ``compare_<key>/`` (the
report's figures of the runs along that key, the other keys at their first
value, seed 0, overlaid: with the study's grid, its Figures 32 and 33).
"""

from __future__ import annotations

import argparse
import csv
import io
import itertools
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any, NoReturn, TextIO

from avapp.errors import AvappError, ConfigError

# The summary's figures that go into the CSV: every one that depends on the
# run alone (not realtime_factor, a wall-clock figure).
FIGURES = (
    "success",
    "route_completed",
    "lap_time_s",
    "laps",
    "duration_s",
    "route_length_m",
    "cte_rms_m",
    "cte_max_m",
    "course_margin_m",
    "collisions",
    "min_clearance_m",
    "steer_saturation_share",
    "steer_cmd_rate_rms_radps",
    "control_overruns",
    "gate_stops",
    "pose_rmse_m",
    "odometry_only_rmse_m",
    "yaw_rate_rmse_radps",
    "sideslip_rmse_rad",
    "exit_reason",
)
METRICS = (
    ("cte_rms_m", "CTE RMS [m]"),
    ("cte_max_m", "CTE max [m]"),
    ("steer_cmd_rate_rms_radps", "steering rate RMS [rad/s]"),
)


@dataclass(frozen=True)
class GridKey:
    key: str
    values: tuple[str, ...]


@dataclass(frozen=True)
class SweepRun:
    """One run of the grid: picklable, so a pool or a Ray worker can take it."""

    index: int
    scenario: str
    values: tuple[tuple[str, str], ...]  # (key, value) of each grid key
    seed: int
    out_dir: str
    controller: str | None = None
    duration_s: float | None = None
    config_path: str | None = None
    overrides: tuple[str, ...] = ()  # --set keys common to every run (before the grid's)

    @property
    def name(self) -> str:
        parts = [f"{key.rsplit('.', 1)[-1]}={value}" for key, value in self.values]
        return f"{self.index:03d}-{'-'.join(parts) or 'base'}-seed{self.seed}"

    def all_overrides(self) -> list[str]:
        return [*self.overrides, *(f"{key}={value}" for key, value in self.values)]


def parse_grid(text: str) -> GridKey:
    key, sep, values = text.partition("=")
    key = key.strip()
    items = tuple(v.strip() for v in values.split(",") if v.strip())
    if not sep or not key or not items:
        raise ConfigError(f"--grid {text!r}: expected SECTION.KEY=V1,V2,...")
    if len(set(items)) != len(items):
        raise ConfigError(f"--grid {text!r}: a value is given twice")
    return GridKey(key, items)


def plan(
    scenario: str,
    grid: Sequence[GridKey],
    seeds: int,
    out_dir: FsPath,
    *,
    controller: str | None = None,
    duration_s: float | None = None,
    config_path: FsPath | None = None,
    overrides: Sequence[str] = (),
) -> list[SweepRun]:
    """Every grid point times every seed, in grid order (the last key varies fastest, then the seed)."""
    keys = [g.key for g in grid]
    if len(set(keys)) != len(keys):
        raise ConfigError("--grid: a key is given twice")
    runs = []
    for index, (combo, seed) in enumerate(
        itertools.product(itertools.product(*(g.values for g in grid)), range(seeds))
    ):
        runs.append(
            SweepRun(
                index=index,
                scenario=scenario,
                values=tuple(zip(keys, combo, strict=True)),
                seed=seed,
                out_dir=str(out_dir / "runs"),
                controller=controller,
                duration_s=duration_s,
                config_path=str(config_path) if config_path else None,
                overrides=tuple(overrides),
            )
        )
    return runs


def check(runs: Sequence[SweepRun]) -> None:
    """Every grid point's config and the scenario load (a bad key fails here, before any run)."""
    from avapp.config import load_config
    from avapp.platform import RunOptions, platform_class

    seen: set[tuple[str, ...]] = set()
    for run in runs:
        overrides = tuple(run.all_overrides())
        if overrides in seen:
            continue
        seen.add(overrides)
        config = load_config(run.config_path, list(overrides))
        platform_class("sim")(config, RunOptions(scenario=run.scenario, fast=True))


def run_one(run: SweepRun) -> dict[str, Any]:
    """Run one grid point (in a worker process) and return its CSV row."""
    import asyncio

    from avapp import log
    from avapp.app import build_app
    from avapp.config import load_config
    from avapp.platform import RunOptions

    log.configure("error")
    config = load_config(run.config_path, run.all_overrides())
    out = FsPath(run.out_dir) / run.name
    options = RunOptions(
        scenario=run.scenario,
        fast=True,
        duration_s=run.duration_s,
        seed=run.seed,
        controller=run.controller or config.app.controller,
        out_dir=out,
    )
    app = build_app(config, options)
    exit_code = asyncio.run(app.run())
    summary = app.summary or {}
    row: dict[str, Any] = {"run": run.index}
    row.update(dict(run.values))
    row["seed"] = run.seed
    row["exit_code"] = exit_code
    for name in FIGURES:
        row[name] = summary.get(name)
    row["dir"] = f"runs/{run.name}"
    return row


# --- executors ------------------------------------------------------------------------------------


class Progress:
    """A one-line progress bar with elapsed time and ETA, on ``stream`` (stderr)."""

    def __init__(self, total: int, stream: TextIO | None = None, width: int = 30) -> None:
        self.total = total
        self.done = 0
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.start_s = time.monotonic()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def line(self) -> str:
        elapsed = time.monotonic() - self.start_s
        share = self.done / self.total if self.total else 1.0
        filled = round(self.width * share)
        eta = elapsed / self.done * (self.total - self.done) if self.done else math.nan
        eta_text = _clock(eta) if math.isfinite(eta) else "--:--"
        bar = "#" * filled + "-" * (self.width - filled)
        return f"sweep [{bar}] {self.done}/{self.total} {100 * share:3.0f} % elapsed {_clock(elapsed)} ETA {eta_text}"

    def advance(self) -> None:
        self.done += 1
        self.show()

    def show(self) -> None:
        if self._tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()


def _clock(seconds: float) -> str:
    seconds = max(0, round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def run_pool(runs: Sequence[SweepRun], jobs: int, progress: Progress | None = None) -> list[dict[str, Any]]:
    """The runs on a local process pool (spawned workers: nothing of this process's state leaks in)."""
    import multiprocessing

    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        pending: set[Future[dict[str, Any]]] = {pool.submit(run_one, run) for run in runs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                rows.append(future.result())
                if progress is not None:
                    progress.advance()
    return sorted(rows, key=lambda row: int(row["run"]))


def run_ray(
    runs: Sequence[SweepRun], address: str, jobs: int, progress: Progress | None = None
) -> list[dict[str, Any]]:
    """The runs as Ray tasks: on a cluster started here (``local``) or on the one at ``address``."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray: ray is not installed (pip install 'avapp[ray]')") from None
    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False, configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(run_one)
        pending = [task.remote(run) for run in runs]
        rows: list[dict[str, Any]] = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            rows.extend(ray.get(done))
            if progress is not None:
                progress.advance()
    finally:
        if started:
            ray.shutdown()
    return sorted(rows, key=lambda row: int(row["run"]))


# --- outputs --------------------------------------------------------------------------------------


def csv_text(rows: Sequence[dict[str, Any]], grid: Sequence[GridKey]) -> str:
    """The sweep's CSV: one row per run, floats as their exact shortest text."""
    columns = ["run", *(g.key for g in grid), "seed", "exit_code", *FIGURES, "dir"]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row.get(c) is None else _cell(row.get(c)) for c in columns])
    return buffer.getvalue()


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _as_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def write_plots(out_dir: FsPath, rows: Sequence[dict[str, Any]], grid: Sequence[GridKey]) -> list[FsPath]:
    """Per grid key with two values or more: the metrics against its values, and the runs along it overlaid."""
    from avapp.plot import Panel, Series, palette, render_chart, write_image
    from avapp.report import write_figures

    written: list[FsPath] = []
    for g in grid:
        if len(g.values) < 2:
            continue
        short = g.key.rsplit(".", 1)[-1]
        others = [o for o in grid if o.key != g.key]
        numeric = all(math.isfinite(_as_float(v)) for v in g.values)
        xs = [_as_float(v) if numeric else float(i) for i, v in enumerate(g.values)]
        panels = []
        for metric, label in METRICS:
            series = []
            for k, combo in enumerate(itertools.product(*(o.values for o in others))):
                fixed = dict(zip((o.key for o in others), combo, strict=True))
                ys = []
                for value in g.values:
                    picked = [
                        float(r[metric])
                        for r in rows
                        if str(r[g.key]) == value
                        and all(str(r[o]) == v for o, v in fixed.items())
                        and isinstance(r.get(metric), (int, float))
                    ]
                    ys.append(sum(picked) / len(picked) if picked else math.nan)
                name = ", ".join(f"{o.rsplit('.', 1)[-1]}={v}" for o, v in fixed.items()) or short
                series.append(Series(name, _array(xs), _array(ys), palette(k)))
                series.append(Series("", _array(xs), _array(ys), palette(k), style="dots"))
            panels.append(Panel(label, tuple(series)))
        x_label = f"{g.key}" + ("" if numeric else f" (values: {', '.join(g.values)})")
        image = render_chart(f"sweep: figures against {short} (mean over seeds)", panels, x_label=x_label)
        path = out_dir / f"metrics_{short}.png"
        write_image(path, image)
        written.append(path)
        # The runs along this key, the other keys at their first value, seed 0.
        first = {o.key: o.values[0] for o in others}
        along = [r for r in rows if int(r["seed"]) == 0 and all(str(r[k]) == v for k, v in first.items())]
        dirs = [out_dir / str(r["dir"]) for r in along]
        if all((d / "log.mcap").is_file() for d in dirs) and dirs:
            labels = [f"{short}={r[g.key]}" for r in along]
            written += write_figures(dirs, out_dir / f"compare_{short}", labels)
    return written


def _array(values: Iterable[float]) -> Any:
    import numpy as np

    return np.asarray(list(values), dtype=float)


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    csv_path: FsPath
    plots: list[FsPath] = field(default_factory=list)
    wall_s: float = 0.0


def sweep(
    runs: Sequence[SweepRun],
    grid: Sequence[GridKey],
    out_dir: FsPath,
    *,
    jobs: int,
    ray_address: str | None = None,
    progress: Progress | None = None,
    plots: bool = True,
) -> SweepResult:
    start_s = time.monotonic()
    out_dir.mkdir(parents=True, exist_ok=True)
    if progress is not None:
        progress.show()
    use_ray = ray_address is not None
    rows = run_ray(runs, ray_address or "local", jobs, progress) if use_ray else run_pool(runs, jobs, progress)
    csv_path = out_dir / "sweep.csv"
    tmp = out_dir / ".sweep.csv.tmp"
    tmp.write_text(csv_text(rows, grid), encoding="utf-8")
    os.replace(tmp, csv_path)
    written = write_plots(out_dir, rows, grid) if plots else []
    return SweepResult(rows, csv_path, written, time.monotonic() - start_s)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main(argv: Sequence[str], *, stream: TextIO | None = None, run_sweep: Callable[..., SweepResult] = sweep) -> int:
    """``avapp sweep``: a parameter grid of lock-step simulator runs; a CSV and comparison plots."""
    parser = _Parser(prog="avapp sweep", description=(main.__doc__ or "").splitlines()[0])
    parser.add_argument("--scenario", required=True, help="simulator scenario name or file")
    parser.add_argument(
        "--grid", action="append", default=[], metavar="SECTION.KEY=V1,V2,...", help="a config key and its values"
    )
    parser.add_argument("--seeds", type=_positive_int, default=1, metavar="N", help="seeds 0..N-1 for each point")
    parser.add_argument("--ray", metavar="ADDRESS|local", help="run on a Ray cluster (local: start one here)")
    parser.add_argument("--jobs", type=_positive_int, default=os.cpu_count() or 1, help="parallel runs")
    parser.add_argument("--out", type=FsPath, required=True, metavar="DIR", help="where the runs, CSV and plots go")
    parser.add_argument("--duration", type=float, metavar="S", help="each run's duration (default: the scenario's)")
    parser.add_argument("--controller", choices=("sliding", "pursuit"), help="lateral controller")
    parser.add_argument("--config", type=FsPath, metavar="PATH", help="config file under every run")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="for every run")
    parser.add_argument("--no-plots", action="store_true", help="the CSV only")
    try:
        args = parser.parse_args(list(argv))
        if not args.grid:
            raise ConfigError("--grid: give at least one SECTION.KEY=V1,V2,...")
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ConfigError(f"--duration: must be a number > 0, got {args.duration}")
        grid = [parse_grid(text) for text in args.grid]
        runs = plan(
            args.scenario,
            grid,
            args.seeds,
            args.out,
            controller=args.controller,
            duration_s=args.duration,
            config_path=args.config,
            overrides=args.set,
        )
        check(runs)
        from avapp.app import check_out_dir

        check_out_dir(args.out)
        result = run_sweep(
            runs,
            grid,
            args.out,
            jobs=args.jobs,
            ray_address=args.ray,
            progress=Progress(len(runs), stream),
            plots=not args.no_plots,
        )
    except AvappError as error:
        print(f"avapp sweep: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"avapp sweep: {error.strerror or error}", file=sys.stderr)
        return 2
    failed = [row for row in result.rows if row["exit_code"] != 0]
    print(f"{result.csv_path}: {len(result.rows)} runs in {result.wall_s:.1f} s; {len(result.plots)} plots")
    for row in failed:
        print(f"run {row['dir']} ended with exit code {row['exit_code']}", file=sys.stderr)
    return 1 if failed else 0
