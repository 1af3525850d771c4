"""Driver backends picked by config name, imported only when chosen.

The lazy import keeps hardware-only modules (serial ports, V4L2) out of a
simulator run and the simulator out of the car's process.
"""

from __future__ import annotations

import importlib
from typing import Any

from avapp.errors import ConfigError

# kind -> backend name -> "module:Class"
BACKENDS: dict[str, dict[str, str]] = {
    "motor": {"sim": "avapp.sim.drivers:SimMotorController"},
    "servo": {"sim": "avapp.sim.drivers:SimSteeringServo"},
}


def backend_class(kind: str, name: str) -> type[Any]:
    """The class registered for device ``kind`` under ``name``."""
    try:
        backends = BACKENDS[kind]
    except KeyError:
        raise ConfigError(f"drivers: unknown device kind {kind!r}") from None
    try:
        target = backends[name]
    except KeyError:
        known = ", ".join(sorted(backends))
        raise ConfigError(f"drivers.{kind}: unknown backend {name!r} (available: {known})") from None
    module_name, _, class_name = target.partition(":")
    module = importlib.import_module(module_name)
    cls: type[Any] = getattr(module, class_name)
    return cls
