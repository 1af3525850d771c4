"""The car's device drivers, picked by config name, imported only when chosen.

Every factory has one signature: ``factory(section, shared) -> device``, with
its config section (``[drivers]``) and the resources it shares with the
others (``CarResources``: the one serial link that the VESC's motor and servo
outputs share). The lazy import keeps hardware-only modules (serial ports,
V4L2) out of a simulator run; the simulator's devices are its own
(``avapp.sim.drivers``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from avapp.errors import ConfigError

# kind -> driver name -> "module:factory". The VESC, V4L2/CSI camera and
# joystick drivers register here.
DRIVERS: dict[str, dict[str, str]] = {
    "motor": {"vesc": "avapp.drivers.vesc.driver:vesc_motor"},
    "servo": {"vesc": "avapp.drivers.vesc.driver:vesc_servo"},
    "camera": {
        "v4l2": "avapp.drivers.cameras:v4l2_camera",
        "csi": "avapp.drivers.cameras:csi_camera",
        "file": "avapp.drivers.cameras:file_camera",
    },
}


def driver_factory(kind: str, name: str) -> Callable[..., Any]:
    """The factory registered for device ``kind`` under ``name``."""
    try:
        drivers = DRIVERS[kind]
    except KeyError:
        raise ConfigError(f"drivers: unknown device kind {kind!r}") from None
    try:
        target = drivers[name]
    except KeyError:
        known = ", ".join(sorted(drivers)) or "none yet"
        raise ConfigError(
            f"drivers.{kind} = {name!r}: no such {kind} driver in this build (available: {known}); run with --sim"
        ) from None
    module_name, _, factory_name = target.partition(":")
    factory: Callable[..., Any] = getattr(importlib.import_module(module_name), factory_name)
    return factory
