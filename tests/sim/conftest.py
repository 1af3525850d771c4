"""Closed-loop runs of the whole app on the simulator, in lock-step time."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from avapp.app import App, build_app
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.sim.platform import TRUTH_PERCEPTION, SimPlatform
from avapp.sim.world import SimWorld

RunSim = Callable[..., tuple[dict[str, Any], Path]]

# The command line's fast path: truth perception (the cameras are the default).
TRUTH_ARGS = ("--set", TRUTH_PERCEPTION)


def sim_app(tmp_path: Path, scenario: str = "cone-track", *, overrides: tuple[str, ...] = (), **options: Any) -> App:
    """The app on the simulator, lock-step, writing into ``tmp_path``: on truth perception
    unless ``overrides`` choose the cone source (the cameras are the default, and slow)."""
    options.setdefault("fast", True)
    return build_app(
        load_config(None, truth_unless_set(overrides)), RunOptions(scenario=scenario, out_dir=tmp_path, **options)
    )


def truth_unless_set(overrides: tuple[str, ...] | list[str]) -> list[str]:
    """``overrides`` after the fast path's key, unless they set ``sim.perception`` themselves."""
    chosen = any(o.replace(" ", "").startswith("sim.perception=") for o in overrides)
    return list(overrides) if chosen else [TRUTH_PERCEPTION, *overrides]


def world_of(app: App) -> SimWorld:
    assert isinstance(app.platform, SimPlatform) and app.platform.world is not None
    return app.platform.world


@pytest.fixture
def run_sim(tmp_path: Path) -> RunSim:
    def run(
        scenario: str,
        *,
        controller: str = "sliding",
        seed: int = 0,
        overrides: tuple[str, ...] = (),
        duration_s: float | None = None,
        name: str = "run",
        laps: int = 1,
    ) -> tuple[dict[str, Any], Path]:
        out = tmp_path / name
        app = sim_app(
            out, scenario, overrides=overrides, duration_s=duration_s, seed=seed, controller=controller, laps=laps
        )
        assert asyncio.run(app.run()) == 0
        summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
        return summary, out

    return run
