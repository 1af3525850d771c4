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

    def mission(self) -> Mission:  # pragma: no cover - reached once the drivers exist
        raise ConfigError("car platform: no route source in this build yet (missions come with localization)")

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
        return Parts(devices=devices)
