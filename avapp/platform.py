"""Platforms: what the app runs on, the car or the simulator.

A platform supplies the mission (route, start, speed), builds the devices
named in config through typed factories (each gets its config section and
the shared resources it needs: the serial link of the VESC, the sim world),
and adds its own nodes (the simulator's plant and ground-truth sources).
The app above it is the same on both.

``PLATFORMS`` maps a name to its class, imported only when chosen: the car's
process never loads ``avapp.sim``, the simulator never opens a serial port.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

from avapp.config import Config
from avapp.drivers.nodes import Devices
from avapp.errors import ConfigError
from avapp.pipeline.nodes import BuildContext, Mission
from avapp.pipeline.odometry import Pose2D
from avapp.runtime import Node
from avapp.topics import TopicSpec

PLATFORMS: dict[str, str] = {
    "sim": "avapp.sim.platform:SimPlatform",
    "car": "avapp.drivers.car:CarPlatform",
    "replay": "avapp.replay:ReplayPlatform",
}


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """The command line's choices for one run."""

    scenario: str | None = None  # sim only: name or file; None = sim.scenario
    fast: bool = False  # lock-step virtual time
    duration_s: float | None = None  # None: the scenario's max_duration_s (sim), unlimited (car)
    seed: int = 0
    controller: str = "sliding"
    out_dir: FsPath | None = None
    status_line: bool = False
    top_speed_mps: float | None = None  # None: the scenario's, else the config's
    start: Pose2D | None = None  # sim only: None = the scenario's start pose
    faults: tuple[str, ...] = ()  # sim only: --fault NAME[@T_S[+DUR_S]] texts
    laps: int = 1  # sim only: times round a closed course
    vesc: str = "sim"  # sim only: "sim" devices, or the car's VESC driver on an "emulator" over a pty


@dataclass
class Parts:
    """What a platform adds to the app."""

    devices: Devices
    nodes: list[Node] = field(default_factory=list)
    topics: list[TopicSpec[Any]] = field(default_factory=list)
    # Published once at start, after the run's info and route.
    once: list[tuple[TopicSpec[Any], Any]] = field(default_factory=list)
    estimator: Node | None = None  # None: the pipeline's, by name
    # The largest CTE the course allows, for the summary's success (None: none given).
    course_margin_m: float | None = None
    # Applied by the app to each of its own nodes (the simulator injects faults this way).
    wrap_node: Callable[[Node], Node] | None = None


class Platform(ABC):
    """The car or the simulator, under the same app."""

    name: str = ""

    def __init__(self, config: Config, options: RunOptions) -> None:
        self.config = config
        self.options = options

    @classmethod
    def list_scenarios(cls) -> list[tuple[str, str]]:
        """(name, description) of the scenarios this platform can run (none on the car)."""
        return []

    @classmethod
    def list_faults(cls) -> list[tuple[str, str, str]]:
        """(name, target, description) of the faults this platform can inject (none on the car)."""
        return []

    @property
    @abstractmethod
    def vehicle_name(self) -> str:
        """The vehicle profile to drive (``[vehicle.NAME]`` and ``[control.NAME]``)."""

    @abstractmethod
    def mission(self) -> Mission: ...

    @abstractmethod
    def build(self, ctx: BuildContext) -> Parts:
        """Open the devices and make the platform's nodes; raise the project's errors."""

    def own_run(self) -> Coroutine[Any, Any, int] | None:
        """A run the platform acts out itself instead of one app's (the simulator's process restart), or None."""
        return None


def platform_class(name: str) -> type[Platform]:
    try:
        target = PLATFORMS[name]
    except KeyError:
        raise ConfigError(f"unknown platform {name!r} (available: {', '.join(PLATFORMS)})") from None
    module_name, _, class_name = target.partition(":")
    cls: type[Platform] = getattr(importlib.import_module(module_name), class_name)
    return cls
