"""Run log cost per message: writing (encode, chunk, compress, flush) and reading back.

Writes ``--messages`` VehicleState messages to a temporary ``log.mcap`` with the
default flush interval, then a mix of the app's topics at their rates, and reads
each file back with ``read_messages``. Prints microseconds per message (the best
of ``--repeat`` runs) and the bytes per message on disk.

Then the figure that counts, the log's cost inside the app: the cone-track
scenario in lock-step time, its run loop timed with the log and with
``RunLogWriter.write`` replaced by a no-op, in turns, ``--app-repeat`` times
each. The difference of the best loop times, per message logged, is what one
message costs the run (its share of the chunk compression, the flushes and the
message indexes included, and of what the log does to the caches); the
``write()`` calls are also timed one by one, in a run of their own.

    python -m benchmarks.runlog_write [--messages N] [--repeat R] [--app-repeat A]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from avapp.messages import (
    ActuatorCommand,
    Cone,
    ConeDetections,
    ControlCommand,
    GateState,
    MotorTelemetry,
    VehicleState,
)
from avapp.runlog import RunLogWriter, read_messages, topic_counts

Sample = tuple[str, object, float]
APP_SCENARIO = "cone-track"


def vehicle_states(n: int) -> list[Sample]:
    out: list[Sample] = []
    for i in range(n):
        t = i * 0.01
        out.append(
            (
                "vehicle_state",
                VehicleState(t, math.cos(t), math.sin(t), t % math.tau, 1.5 + 0.1 * math.sin(t), 0.01 * t, 0.3, 0.05),
                t,
            )
        )
    return out


def app_mix(n: int) -> list[Sample]:
    """The app's topics in the proportions of their rates (100, 100, 100, 50 and 15 Hz)."""
    out: list[Sample] = []
    tick = 0
    while len(out) < n:
        t = tick * 0.01
        out.append(("vehicle_state", VehicleState(t, math.cos(t), math.sin(t), t, 1.5, 0.0, 0.3, 0.05), t))
        out.append(("control_command", ControlCommand(t, 0.05, 0.2, 1.5, 0.01, t, False, False, "sliding"), t))
        out.append(("actuator_command", ActuatorCommand(t, 0.05, 0.2, 0.0, GateState.ENGAGED), t))
        if tick % 2 == 0:
            out.append(("motor_telemetry", MotorTelemetry(t, 3000.0 + tick, 0.2, 1.1, 7.4, tick), t))
        if tick % 7 == 0:
            cones = tuple(Cone(1.0 + k, (-1) ** k * 0.3, 0.9) for k in range(8))
            out.append(("cones", ConeDetections(t, cones, "truth"), t))
        tick += 1
    return out[:n]


TYPES: dict[str, type] = {
    "vehicle_state": VehicleState,
    "control_command": ControlCommand,
    "actuator_command": ActuatorCommand,
    "motor_telemetry": MotorTelemetry,
    "cones": ConeDetections,
}


def bench(name: str, make: Callable[[int], list[Sample]], n: int, repeat: int, directory: Path) -> None:
    """The best of ``repeat`` runs (the least disturbed by the rest of the machine)."""
    samples = make(n)
    path = directory / "log.mcap"
    write_s = read_s = math.inf
    for _ in range(repeat):
        start = time.perf_counter()
        with RunLogWriter(path) as log:  # the default flush interval, summary written at close
            for topic, cls in TYPES.items():
                log.add_topic(topic, cls)
            for topic, message, t in samples:
                log.write(topic, message, log_time_s=t)
        write_s = min(write_s, time.perf_counter() - start)
        start = time.perf_counter()
        count = sum(1 for _ in read_messages(path))
        read_s = min(read_s, time.perf_counter() - start)
        assert count == n
    size = path.stat().st_size
    print(f"{name:14s} {n:9d} {write_s / n * 1e6:10.2f} {read_s / n * 1e6:10.2f} {size / n:10.1f}")


def app_loop_s(directory: Path, *, logged: bool = True) -> float:
    """The run loop's wall time of one lock-step run of the app (uvloop, as ``avapp`` runs)."""
    import uvloop

    from avapp.app import build_app
    from avapp.config import load_config
    from avapp.platform import RunOptions
    from avapp.sim.platform import TRUTH_PERCEPTION

    app = build_app(
        load_config(None, [TRUTH_PERCEPTION]), RunOptions(scenario=APP_SCENARIO, fast=True, out_dir=directory)
    )
    try:
        uvloop.run(app.run())
    except Exception:
        if logged:
            raise
        # without the messages the run ends in an error at the report, after the loop was timed
    return app.loop_wall_s


def bench_app(repeat: int, directory: Path) -> None:
    from avapp import log

    log.configure("error")
    real = RunLogWriter.write

    def no_op(self: RunLogWriter, topic: str, message: object, **times: Any) -> None:
        return None

    loops: dict[str, list[float]] = {"log": [], "no log": []}
    messages = 0
    try:
        for k in range(repeat):
            for mode in loops:
                RunLogWriter.write = real if mode == "log" else no_op  # type: ignore[method-assign]
                out = directory / f"app-{mode.replace(' ', '-')}-{k}"
                loops[mode].append(app_loop_s(out, logged=mode == "log"))
                if mode == "log":
                    messages = sum(topic_counts(out / "log.mcap").values())
        calls: list[int] = []

        def timed(self: RunLogWriter, topic: str, message: object, **times: Any) -> None:
            start = time.perf_counter_ns()
            real(self, topic, message, **times)
            calls.append(time.perf_counter_ns() - start)

        RunLogWriter.write = timed  # type: ignore[method-assign]
        app_loop_s(directory / "app-timed")
    finally:
        RunLogWriter.write = real  # type: ignore[method-assign]
    with_log, without = min(loops["log"]), min(loops["no log"])
    print(
        f"\nin the app: {APP_SCENARIO}, lock-step, {messages} messages; best loop of {repeat}: "
        f"{with_log:.3f} s with the log, {without:.3f} s without"
    )
    print(f"  the log's cost per message in the run:  {(with_log - without) / messages * 1e6:6.2f} us")
    print(f"  write() calls timed one by one, mean:   {sum(calls) / len(calls) / 1e3:6.2f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=200_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--app-repeat", type=int, default=5, help="runs of the app with and without the log (0: none)")
    args = parser.parse_args()
    print(f"{'stream':14s} {'messages':>9s} {'write us':>10s} {'read us':>10s} {'bytes/msg':>10s}")
    with tempfile.TemporaryDirectory() as tmp:
        bench("vehicle_state", vehicle_states, args.messages, args.repeat, Path(tmp))
        bench("app mix", app_mix, args.messages, args.repeat, Path(tmp))
        if args.app_repeat > 0:
            bench_app(args.app_repeat, Path(tmp))


if __name__ == "__main__":
    main()
