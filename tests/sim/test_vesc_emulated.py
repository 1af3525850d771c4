"""The whole app on the simulator with its VESC emulated: the car's serial driver over a pty.

The simulator's platform with its motor and servo replaced by the ones
``open_emulated_vesc`` builds, as ``avapp --sim --vesc emulator`` does: every
command and every telemetry reading crosses the pty in the firmware's bytes.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from avapp.app import App
from avapp.config import load_config
from avapp.drivers.vesc.driver import VescMotorController
from avapp.pipeline.nodes import BuildContext
from avapp.platform import Parts, RunOptions
from avapp.sim.platform import PlantNode, SimPlatform
from avapp.sim.vesc_emulator import open_emulated_vesc


class EmulatedVescSim(SimPlatform):
    close_vesc: Callable[[], None] | None = None

    def build(self, ctx: BuildContext) -> Parts:
        parts = super().build(ctx)
        assert self.world is not None
        plant = next(node for node in parts.nodes if isinstance(node, PlantNode))
        clock = ctx.clock
        motor, servo, self.close_vesc = open_emulated_vesc(
            self.world,
            ctx.vehicle,
            self.config.drivers,
            sync=lambda: plant.advance_to(clock.now()),
            max_duty=self.config.safety.max_duty,
        )
        parts.devices.motor, parts.devices.servo = motor, servo
        return parts


def _run(platform_class: type[SimPlatform], out: Path) -> tuple[dict[str, Any], App]:
    config = load_config(None, [])
    options = RunOptions(scenario="cone-track", out_dir=out, fast=True)
    app = App(config, options, platform_class(config, options))
    try:
        assert asyncio.run(app.run()) == 0
    finally:
        if isinstance(app.platform, EmulatedVescSim) and app.platform.close_vesc is not None:
            app.platform.close_vesc()
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary, app


def test_cone_track_through_the_emulated_vesc_completes_as_the_plain_sim(tmp_path: Path) -> None:
    plain, _ = _run(SimPlatform, tmp_path / "plain")
    emulated, app = _run(EmulatedVescSim, tmp_path / "emulated")
    assert isinstance(app.devices.motor, VescMotorController)
    assert app.devices.motor.link.closed and app.devices.motor.values is not None
    assert plain["route_completed"] and emulated["route_completed"]
    assert emulated["collisions"] == plain["collisions"] == 0
    # The same closed loop: a command reaches the world a little later over the pty than
    # in the plain sim (asynchronously to the lock-step clock), so not bit-identical.
    assert abs(emulated["cte_rms_m"] - plain["cte_rms_m"]) < 0.1 * plain["cte_rms_m"]
    assert abs(emulated["duration_s"] - plain["duration_s"]) < 0.2
