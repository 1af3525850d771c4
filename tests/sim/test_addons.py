"""An add-on node joins a run by one line in ``avapp.addons.ADDONS``: built from its config, logged."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from avapp import addons
from avapp.runlog import topic_counts
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import CONTROL_COMMAND, TopicSpec
from tests.sim.conftest import sim_app

if TYPE_CHECKING:
    from avapp.drivers.nodes import Devices
    from avapp.pipeline.nodes import BuildContext


@dataclass(frozen=True, slots=True)
class Odometer:
    stamp_s: float
    distance_m: float


ODOMETER = TopicSpec("odometer", Odometer, 10.0, "odometer", "distance along the route")


class OdometerNode(Node):
    name = "odometer"
    inputs = (CONTROL_COMMAND,)
    outputs = (ODOMETER,)
    declares = (ODOMETER,)
    trigger = Rate(10.0)

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        command = inputs.latest(CONTROL_COMMAND)
        return {ODOMETER: Odometer(now_s, command.path_progress_m if command else 0.0)}


def odometer_nodes(ctx: BuildContext, devices: Devices) -> list[Node]:
    # An add-on reads its own switch; here the scenario's name stands in for a config section.
    return [OdometerNode()] if ctx.mission.name == "cone-track" else []


def test_an_addon_declared_in_the_table_joins_the_run_and_is_logged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(addons.ADDONS, "odometer", f"{__name__}:odometer_nodes")
    app = sim_app(tmp_path, duration_s=2.0)
    assert "odometer" in [n.name for n in app.nodes]
    assert asyncio.run(app.run()) == 0
    assert topic_counts(tmp_path / "log.mcap")["odometer"] == 21


def test_an_addon_that_is_off_adds_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(addons.ADDONS, "odometer", f"{__name__}:odometer_nodes")
    app = sim_app(tmp_path, duration_s=2.0, scenario="slalom")
    assert "odometer" not in [n.name for n in app.nodes]
