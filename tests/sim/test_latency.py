"""Sensor latency in the simulator, and the controller's compensation of it.

Every source samples the truth at its capture instant, stamps the message
with it and publishes it its latency later; the run log keeps both times.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from avapp.config import SimTimingConfig
from avapp.runlog import read_messages
from tests.sim.conftest import RunSim

DEFAULTS = SimTimingConfig()


def _lags_s(out: Path, topic: str) -> npt.NDArray[np.float64]:
    """log time (the app clock at publication) minus capture stamp of every message of ``topic``."""
    return np.array([m.log_time_s - m.message.stamp_s for m in read_messages(out / "log.mcap", [topic])])


def test_realistic_sensors_deliver_late_with_their_capture_stamps(run_sim: RunSim) -> None:
    s, out = run_sim("cone-track", duration_s=3.0)
    assert s["messages"]["vehicle_state"] > 200
    state_lag = _lags_s(out, "vehicle_state")
    assert np.allclose(state_lag, DEFAULTS.state_latency_s, atol=1e-6)
    cones_lag = _lags_s(out, "cones")
    assert np.allclose(cones_lag, DEFAULTS.cones_latency_s, atol=0.01)  # captured on the 15 Hz grid
    # Telemetry is stamped on receipt, as on the car; its content is older:
    # the VESC's reply describes the plant as it was one serial round trip
    # before (on the plant's 10 ms grid), in the VESC's integer units.
    log = out / "log.mcap"
    truth_erpm = {round(m.log_time_s, 6): m.message.erpm for m in read_messages(log, ["sim_truth"])}
    telemetry = [m.message for m in read_messages(log, ["motor_telemetry"])]
    assert np.allclose(_lags_s(out, "motor_telemetry"), 0.0, atol=1e-6)
    for t in telemetry[1:]:
        assert t.erpm == round(truth_erpm[round(t.stamp_s - 0.01, 6)]), t.stamp_s
    assert any(t.erpm > 0 for t in telemetry)


def test_ideal_sensors_deliver_at_once(run_sim: RunSim) -> None:
    _, out = run_sim("cone-track", duration_s=2.0, overrides=('sim.timing.profile="ideal"',))
    for topic in ("vehicle_state", "cones", "motor_telemetry"):
        assert np.allclose(_lags_s(out, topic), 0.0, atol=1e-6), topic


def test_without_compensation_50_ms_of_state_delay_hits_cones(run_sim: RunSim) -> None:
    """The finding that made the predictor necessary (36 hits on this seed), the controller alone."""
    late = ("sim.timing.state_latency_s=0.05", "prediction.enabled=false")
    s, _ = run_sim("cone-track", overrides=(*late, "watchdog.enabled=false"))
    assert s["collisions"] > 10
    assert s["steer_saturation_share"] > 0.3
    # The collision watchdog behind the same late controller: it brakes and steers clear.
    guarded, out = run_sim("cone-track", overrides=late, name="guarded")
    assert guarded["collisions"] == 0 and guarded["route_completed"]
    vetoes = [m.message for m in read_messages(out / "log.mcap", ["collision_verdict"]) if m.message.brake]
    assert len(vetoes) > 20


@pytest.mark.parametrize("controller", ["sliding", "pursuit"])
@pytest.mark.parametrize("latency_s", [0.05, 0.15])
def test_compensated_state_delay_still_drives_clean(run_sim: RunSim, controller: str, latency_s: float) -> None:
    """150 ms is about four YOLOv7-tiny runs at the study's 36 ms per image."""
    s, _ = run_sim("cone-track", controller=controller, overrides=(f"sim.timing.state_latency_s={latency_s}",))
    assert s["route_completed"] and s["collisions"] == 0
    assert s["cte_rms_m"] <= 0.03
    assert s["steer_saturation_share"] < 0.01
