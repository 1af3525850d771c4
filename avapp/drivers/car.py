"""The ``car`` platform: the real devices, named in ``[drivers]``.

It builds each device through its registered factory (``drivers/registry.py``)
with the ``[drivers]`` section and the shared ``CarResources``. A device whose
driver is not in this build stops start-up with one line naming it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from avapp.config import Config
from avapp.drivers.nodes import Devices
from avapp.drivers.registry import driver_factory
from avapp.errors import ConfigError
from avapp.pipeline.nodes import BuildContext, Mission
from avapp.platform import Parts, Platform, RunOptions


@dataclass(frozen=True)
class CarResources:
    """What the car's drivers share: the serial link to the VESC (port, baud rate)."""

    serial_port: str
    serial_baudrate: int


class CarPlatform(Platform):
    name = "car"

    def __init__(self, config: Config, options: RunOptions) -> None:
        super().__init__(config, options)
        if options.scenario is not None or options.start is not None or options.faults:
            raise ConfigError("--scenario, --start and --fault are for the simulator: add --sim")
        # Resolve the drivers first: a missing one is the first thing to say.
        self._factories = {kind: driver_factory(kind, getattr(config.drivers, kind)) for kind in ("motor", "servo")}

    @property
    def vehicle_name(self) -> str:
        return self.config.app.vehicle

    def mission(self) -> Mission:
        """The course of ``app.course`` (``avapp/course.py``); a ConfigError (one line) without one."""
        from avapp.course import load_course

        path = self.config.app.course
        if path == "none":
            raise ConfigError("car platform: no course to drive: set app.course to a course file (avapp/course.py)")
        return load_course(path).mission(laps=self.options.laps, duration_s=self.options.duration_s)

    def build(self, ctx: BuildContext) -> Parts:  # pragma: no cover - reached once the drivers exist
        from avapp.drivers.cameras import build_cameras
        from avapp.drivers.gamepad import JoystickGamepad

        shared = CarResources(self.config.drivers.serial_port, self.config.drivers.serial_baudrate)
        devices = Devices(
            motor=self._factories["motor"](self.config.drivers, shared),
            servo=self._factories["servo"](self.config.drivers, shared),
            # The cameras stamp frames on the monotonic clock; the app's clock starts at 0.
            cameras=build_cameras(self.config.cameras, shared, time_origin_s=time.monotonic() - ctx.clock.now()),
            # The driver's pad arms the car and takes over (avapp/safety/modes.py).
            gamepad=JoystickGamepad(self.config.gamepad, clock=ctx.clock.now),
        )
        from avapp.pipeline.nodes import ESTIMATORS, camera_perception

        # The cones from the cameras; with a surveyed cone map the EKF localizes against them, else odometry.
        nodes = camera_perception(ctx, devices.cameras) if devices.cameras else []
        estimator = ESTIMATORS["ekf"](ctx) if len(ctx.mission.cone_map_xy) else None
        return Parts(devices=devices, nodes=nodes, estimator=estimator)
