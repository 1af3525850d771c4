"""The collision watchdog in the loop: the adversarial family, normal laps, and nothing past it to the motor.

The full family (200 seeds) is a benchmark (``python -m benchmarks.adversarial``);
here a few seeds run, and the same seed without the watchdog shows what it
prevents.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from avapp.messages import ActuatorCommand
from avapp.runlog import read_messages
from avapp.safety.gate import VETOES
from avapp.sim.families import judge_run
from avapp.sim.platform import SimPlatform
from tests.sim.conftest import RunSim

REPO = Path(__file__).resolve().parents[2]


def test_the_adversarial_family_is_listed_and_varies_by_seed() -> None:
    names = dict(SimPlatform.list_scenarios())
    assert "adversarial" in names and "--seed" in names["adversarial"]
    from avapp.sim.scenario import load_scenario

    a, b = load_scenario("adversarial", seed=1), load_scenario("adversarial", seed=2)
    assert a.start != b.start
    assert a.cones_xy.shape != b.cones_xy.shape or not (a.cones_xy == b.cones_xy).all()
    again = load_scenario("adversarial", seed=1)
    assert again.start == a.start and (again.cones_xy == a.cones_xy).all()


@pytest.mark.parametrize("seed", [0, 3, 12, 19])
def test_full_throttle_at_everything_never_hits_and_always_gets_going_again(run_sim: RunSim, seed: int) -> None:
    summary, out = run_sim("adversarial", seed=seed, duration_s=12.0)
    judged = judge_run(out)
    assert judged.collisions == 0, judged
    assert judged.stops >= 1 and not judged.unrecovered_s, judged
    assert judged.top_speed_mps > 1.5  # the driver does get the car going
    assert summary["exit_reason"] == "duration"


def test_without_the_watchdog_the_same_driver_crashes(run_sim: RunSim) -> None:
    summary, _ = run_sim("adversarial", seed=0, duration_s=12.0, overrides=("watchdog.enabled=false",))
    assert summary["collisions"] > 0


def _vetoed_ticks(out: Path) -> int:
    vetoes = {reason.value for reason in VETOES}
    commands = [m.message for m in read_messages(out / "log.mcap", topics=["actuator_command"])]
    assert commands and all(isinstance(c, ActuatorCommand) for c in commands)
    return sum(1 for c in commands if vetoes & set(c.reasons))


@pytest.mark.parametrize("mode", ["assist", "auto"])
def test_twenty_normal_laps_draw_no_veto(run_sim: RunSim, mode: str) -> None:
    summary, out = run_sim("cone-track", laps=20, overrides=(f'sim.driver_mode="{mode}"',))
    assert summary["route_completed"] and summary["laps"] == 20 and summary["collisions"] == 0
    assert _vetoed_ticks(out) == 0


def test_every_tick_has_its_verdict_in_the_run_log(run_sim: RunSim) -> None:
    # Each tick's verdict is in the run log, for the view and for review.
    summary, out = run_sim("slalom", duration_s=3.0)
    verdicts = [m.message for m in read_messages(out / "log.mcap", topics=["collision_verdict"])]
    assert len(verdicts) == summary["messages"]["actuator_command"]
    assert all(math.isfinite(v.stopping_distance_m) for v in verdicts)
    assert max(v.obstacles_considered for v in verdicts) >= 3  # the slalom's cones near the car (1.2 m apart)


def test_nothing_writes_to_the_actuators_but_the_actuation_node() -> None:
    """Every motor or servo command in the app goes through the gate's ``actuator_command``.

    Allowed: the actuation node (it writes what the gate sent), the smoke test
    (it checks the devices with the app stopped), the loop guard (a brake when
    the gate has stopped ticking) and a device that wraps another
    (``self.inner``), which only passes a command on.
    """
    writer = re.compile(r"\b(\w+(?:\.\w+)*)\.(set_duty|set_current_brake|set_position)\(")
    allowed_files = {
        Path("avapp/drivers/nodes.py"),
        Path("avapp/smoke.py"),
        Path("avapp/safety/liveness.py"),  # the loop guard: only ever a brake, from outside a stalled loop
    }
    found = []
    for path in sorted((REPO / "avapp").rglob("*.py")):
        rel = path.relative_to(REPO)
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            match = writer.search(line)
            if match is None or line.lstrip().startswith("def "):
                continue
            if rel in allowed_files or match.group(1) == "self.inner":
                continue
            found.append(f"{rel}:{number}: {line.strip()}")
    assert not found, found
