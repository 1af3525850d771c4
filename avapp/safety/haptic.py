"""The haptic warning: the driver's pad rumbles while the collision watchdog warns.

The watchdog raises ``collision_verdict.warn`` when the command, held as it
is, would have it brake within ``watchdog.warn_time_s`` (0.5 s): the room
left beyond the stopping distance is less than that long a drive at the
speed the command leads to, and while it brakes. Each tick with the warning,
while the driver's stick commands the throttle (MANUAL, or an override in
ASSIST), the pad gets a rumble pulse (``PULSE_S``, renewed before it ends),
stronger the less room is left: the driver feels it half a second before
the watchdog takes over a steady approach. Not while the system drives: its
command follows the route, which the held-command prediction does not know
(on cone-track it warns on a fifth of a normal lap's ticks, at cones the
route turns away from), and the driver is not the one to act. A pad without
force feedback just does not rumble (``Gamepad.rumble`` says so, once).
Each warning's start and end is an ``events`` message (kind ``haptic``) in
the run log.

**Takeover request.** While the system drives (ASSIST or AUTO with the
system on the throttle), a car the watchdog has held still for
``gamepad.takeover_after_s`` (2 s) will not go on by itself: its path is
blocked (a cone mapped late inside the path it keeps, a box on the route).
The pad then rumbles at full strength, one long pulse a second, and an event
asks the driver to take over, until the car moves or the driver takes the
throttle.

An add-on (``avapp.addons``): on with ``gamepad.rumble``, a pad, the driver
modes and the watchdog.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from avapp.messages import AppEvent, CollisionVerdict
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.safety.modes import ModeOutput, Source
from avapp.safety.modes_node import DRIVE_MODE
from avapp.topics import COLLISION_VERDICT, EVENTS

if TYPE_CHECKING:
    from avapp.drivers.base import Gamepad
    from avapp.drivers.nodes import Devices
    from avapp.pipeline.nodes import BuildContext

# One rumble pulse (s), renewed after RENEW_S so that a held warning feels continuous.
PULSE_S = 0.2
RENEW_S = 0.15
# The weakest pulse (at the warning's start); the strongest when the watchdog brakes.
MIN_STRENGTH = 0.3
# The takeover request: a long full-strength pulse, once a second.
TAKEOVER_PULSE_S = 0.6
TAKEOVER_EVERY_S = 1.0
# Slower than this the car is held still.
HELD_BELOW_MPS = 0.05


def strength(verdict: CollisionVerdict, warn_time_s: float) -> float:
    """0.3 with a full warning time of room left, 1.0 with none (or when braking)."""
    if verdict.brake:
        return 1.0
    room_s = (verdict.contact_distance_m - verdict.stopping_distance_m) / max(abs(verdict.speed_mps), 1e-3)
    if not math.isfinite(room_s):
        return MIN_STRENGTH
    share = min(max(room_s / warn_time_s, 0.0), 1.0)
    return MIN_STRENGTH + (1.0 - MIN_STRENGTH) * (1.0 - share)


class HapticWarningNode(Node):
    """Rumbles ``pad`` while the watchdog's verdict warns."""

    name = "haptic_warning"
    inputs = (COLLISION_VERDICT, DRIVE_MODE)
    outputs = (EVENTS,)
    assert COLLISION_VERDICT.rate_hz is not None
    trigger = Rate(COLLISION_VERDICT.rate_hz)

    def __init__(self, pad: Gamepad, *, warn_time_s: float, takeover_after_s: float = 2.0) -> None:
        self.pad = pad
        self.warn_time_s = warn_time_s
        self.takeover_after_s = takeover_after_s
        self._warning = False
        self._next_pulse_s = -math.inf
        self.pulses = 0
        self._held_since_s: float | None = None  # the system driving, the watchdog holding the car still
        self._takeover = False
        self._next_takeover_s = -math.inf

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        verdict = inputs.fresh(COLLISION_VERDICT)
        mode = inputs.fresh(DRIVE_MODE)
        driving = mode is not None and mode.armed and mode.throttle_source is Source.DRIVER
        warn = driving and verdict is not None and verdict.warn
        out: Outputs = {}
        if warn and verdict is not None and now_s >= self._next_pulse_s:
            level = strength(verdict, self.warn_time_s)
            if self.pad.rumble(level, level, PULSE_S):
                self.pulses += 1
            self._next_pulse_s = now_s + RENEW_S
        if warn != self._warning:
            self._warning = warn
            if not warn:
                self._next_pulse_s = -math.inf
            detail = "rumble: the watchdog warns" if warn else "rumble off"
            if warn and verdict is not None:
                detail += f" ({verdict.contact_distance_m - verdict.stopping_distance_m:.2f} m of room)"
            out = {EVENTS: AppEvent(now_s, "haptic", self.name, detail)}
        # One event a tick: a takeover request's change waits a tick behind a warning's.
        takeover = self._takeover_request(verdict, mode, now_s, announce=not out)
        return out or takeover

    def _takeover_request(
        self, verdict: CollisionVerdict | None, mode: ModeOutput | None, now_s: float, *, announce: bool
    ) -> Outputs:
        """The system held still by the watchdog for ``takeover_after_s``: the driver is asked to take over."""
        system = mode is not None and mode.armed and mode.throttle_source is Source.SYSTEM
        held = (
            system
            and verdict is not None
            and abs(verdict.speed_mps) < HELD_BELOW_MPS
            and (verdict.brake or verdict.allowed_speed_mps < HELD_BELOW_MPS)
        )
        if not held:
            self._held_since_s = None
        elif self._held_since_s is None:
            self._held_since_s = now_s
        asking = self._held_since_s is not None and now_s - self._held_since_s >= self.takeover_after_s
        if asking and now_s >= self._next_takeover_s:
            if self.pad.rumble(1.0, 1.0, TAKEOVER_PULSE_S):
                self.pulses += 1
            self._next_takeover_s = now_s + TAKEOVER_EVERY_S
        if asking == self._takeover or not announce:
            return {}
        self._takeover = asking
        if not asking:
            self._next_takeover_s = -math.inf
            return {EVENTS: AppEvent(now_s, "haptic", self.name, "takeover request off")}
        assert self._held_since_s is not None and verdict is not None
        detail = (
            f"take over: the watchdog has held the car {now_s - self._held_since_s:.1f} s"
            f" ({', '.join(verdict.reasons) or 'stopped'}), the path is blocked"
        )
        return {EVENTS: AppEvent(now_s, "warning", self.name, detail)}


def haptic_nodes(ctx: BuildContext, devices: Devices) -> list[Node]:
    """The add-on's factory: the node when there is a pad, ``gamepad.rumble``, the driver modes and the watchdog."""
    config = ctx.config
    if devices.gamepad is None or not config.gamepad.rumble or not config.watchdog.enabled:
        return []
    if not config.safety.require_arming:
        return []  # no driver modes: the pad does not drive
    return [
        HapticWarningNode(
            devices.gamepad,
            warn_time_s=config.watchdog.warn_time_s,
            takeover_after_s=config.gamepad.takeover_after_s,
        )
    ]
