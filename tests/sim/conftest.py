"""Closed-loop runs of the whole app on the simulator, in lock-step time."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from avapp.config import load_config
from avapp.main import RunOptions, SimApp

RunSim = Callable[..., tuple[dict[str, Any], Path]]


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
    ) -> tuple[dict[str, Any], Path]:
        out = tmp_path / name
        app = SimApp(
            load_config(None, list(overrides)),
            RunOptions(
                scenario=scenario,
                fast=True,
                duration_s=duration_s,
                seed=seed,
                controller=controller,
                out_dir=out,
                status_line=False,
            ),
        )
        assert asyncio.run(app.run()) == 0
        summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
        return summary, out

    return run
