"""The project's exception hierarchy.

Initialization, operation and timeout errors are distinct so that callers can
treat them differently: an initialization error stops start-up with one clear
line, an operation or timeout error becomes a safety event at run time.
"""

from __future__ import annotations


class AvappError(Exception):
    """Base of every error raised on purpose by avapp."""


class ConfigError(AvappError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    The message is one line that names the file and the key.
    """


class ScenarioError(ConfigError):
    """A simulator scenario file is malformed or names something unknown."""


class DriverError(AvappError):
    """Base of device driver errors."""


class DriverInitError(DriverError):
    """A device could not be opened or configured (unplugged, wrong port, missing model)."""


class DriverOperationError(DriverError):
    """A device failed while running (corrupt frame, write failure, fault code)."""


class DriverTimeoutError(DriverError):
    """A device did not answer within its deadline."""
