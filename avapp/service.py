"""systemd's notify protocol: readiness, the watchdog, stopping (``Type=notify``).

``sd_notify`` is one datagram of ``KEY=VALUE`` lines to the AF_UNIX socket
named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace); it needs no library. ``ServiceNode`` speaks it from inside the
app, judged from the topic liveness table (``avapp.topics``: a topic is alive
while its latest message is younger than ``STALE_AFTER_PERIODS`` periods):

- ``READY=1`` once every device's topic has been alive (the motor
  controller's telemetry, every camera's frames) and the control loop runs;
- ``WATCHDOG=1`` on every step while every critical topic is alive: the
  state estimate, the controller's command and the safety gate's command. A
  control loop that hangs or dies stops the pings, systemd kills the process
  after ``WatchdogSec`` and restarts it (``Restart=on-failure``), and the car
  comes back disarmed. A lost device is not critical here: the gate already
  stops the car for it, and a restart would not bring the device back;
- ``STATUS=...`` on every change (``systemctl status avapp`` shows it);
- ``STOPPING=1`` when the app closes its nodes at the end of the run.

The app adds the node with ``attach(app)`` (nothing when not run by systemd).
"""

from __future__ import annotations

import math
import os
import socket
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from avapp import log
from avapp.messages import AppEvent
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import ACTUATOR_COMMAND, CONTROL_COMMAND, EVENTS, MOTOR_TELEMETRY, VEHICLE_STATE, TopicSpec

if TYPE_CHECKING:
    from avapp.app import App

logger = log.get_logger("avapp.service")

# The control loop: if any of these goes stale, the process is not doing its job.
CRITICAL_TOPICS: tuple[TopicSpec[Any], ...] = (VEHICLE_STATE, CONTROL_COMMAND, ACTUATOR_COMMAND)
# Ping at least this many times per WatchdogSec, so one late step never trips it.
_PINGS_PER_WATCHDOG = 4
_MIN_RATE_HZ = 2.0


class Notifier:
    """Sends notify datagrams to one socket; never raises (a service manager gone is not the car's problem)."""

    def __init__(self, address: str) -> None:
        if not address or address[0] not in "/@":
            raise ValueError(f"NOTIFY_SOCKET must be a path or @abstract name, got {address!r}")
        self.address = address
        # Linux abstract namespace: a leading NUL instead of the '@'.
        self._target = "\0" + address[1:] if address.startswith("@") else address
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._socket.setblocking(False)
        self._failed = False

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Notifier | None:
        """The notifier of ``$NOTIFY_SOCKET``, None when not started by systemd (or a form not supported)."""
        address = (os.environ if environ is None else environ).get("NOTIFY_SOCKET", "")
        if not address:
            return None
        try:
            return cls(address)
        except ValueError as error:
            logger.warning("service notifications off", error=str(error))
            return None

    def notify(self, **fields: str) -> bool:
        """Send ``KEY=VALUE`` lines (``notify(READY="1", STATUS="running")``); whether it went."""
        message = "\n".join(f"{key}={value}" for key, value in fields.items()).encode("utf-8")
        try:
            self._socket.sendto(message, self._target)
        except OSError as error:
            if not self._failed:
                self._failed = True
                logger.warning("service notification failed", socket=self.address, error=error.strerror or str(error))
            return False
        self._failed = False
        return True

    def close(self) -> None:
        self._socket.close()


def watchdog_s(environ: Mapping[str, str] | None = None) -> float | None:
    """``WatchdogSec`` as systemd passes it (``$WATCHDOG_USEC``, for ``$WATCHDOG_PID`` if set), else None."""
    env = os.environ if environ is None else environ
    pid = env.get("WATCHDOG_PID")
    if pid and pid != str(os.getpid()):
        return None
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 1e6 if usec > 0 else None


class ServiceNode(Node):
    """Tells systemd about the app from the topic liveness table (see the module docstring)."""

    name = "service"
    outputs = (EVENTS,)

    def __init__(
        self,
        notifier: Notifier,
        *,
        devices: Sequence[TopicSpec[Any]] = (MOTOR_TELEMETRY,),
        critical: Sequence[TopicSpec[Any]] = CRITICAL_TOPICS,
        watchdog_s: float | None = None,
    ) -> None:
        self.notifier = notifier
        self.critical = tuple(critical)
        self.devices = tuple(devices)
        self.feedback = tuple({spec.name: spec for spec in (*self.critical, *self.devices)}.values())
        self.watchdog_s = watchdog_s
        rate_hz = _MIN_RATE_HZ
        if watchdog_s is not None and math.isfinite(watchdog_s) and watchdog_s > 0.0:
            rate_hz = max(rate_hz, _PINGS_PER_WATCHDOG / watchdog_s)
        self.trigger = Rate(rate_hz)
        self.ready = False
        self._status = ""
        self._withheld = False

    def _say(self, status: str, **fields: str) -> None:
        if status != self._status:
            self._status = status
            self.notifier.notify(**fields, STATUS=status)
        elif fields:
            self.notifier.notify(**fields)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        if not self.ready:
            waiting = [spec.name for spec in self.feedback if not inputs.alive(spec)]
            if waiting:
                self._say(f"starting: waiting for {', '.join(waiting)}")
                return {}
            self.ready = True
            logger.info("service ready")
            self._say("running", READY="1", **self._ping())
            return {}
        stale = [spec.name for spec in self.critical if not inputs.alive(spec)]
        if stale:
            # No ping: systemd restarts the process once WatchdogSec passes without one.
            self._say(f"control loop stale: {', '.join(stale)}; watchdog withheld")
            if not self._withheld:
                self._withheld = True
                return {EVENTS: AppEvent(now_s, "warning", self.name, f"watchdog withheld: {', '.join(stale)} stale")}
            return {}
        self._withheld = False
        self._say("running", **self._ping())
        return {}

    def _ping(self) -> dict[str, str]:
        return {"WATCHDOG": "1"} if self.watchdog_s is not None else {}

    def close(self) -> None:
        self.notifier.notify(STOPPING="1", STATUS="stopping: the car is stopped, writing the run's outputs")
        self.notifier.close()


def attach(app: App, environ: Mapping[str, str] | None = None) -> ServiceNode | None:
    """Add the ``service`` node to ``app`` when systemd runs it (``$NOTIFY_SOCKET``); else nothing."""
    notifier = Notifier.from_env(environ)
    if notifier is None:
        return None
    from avapp.drivers.nodes import camera_topic

    cameras = [camera_topic(name, app.config.drivers.camera_rate_hz) for name in app.devices.cameras]
    node = ServiceNode(notifier, devices=(MOTOR_TELEMETRY, *cameras), watchdog_s=watchdog_s(environ))
    app.add_node(node)
    return node
