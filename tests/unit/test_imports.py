"""The car's process never loads the simulator's physics."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_main_without_sim_does_not_import_pymunk() -> None:
    code = (
        "import sys\n"
        "from avapp.main import main\n"
        "assert main([]) == 2\n"  # the hardware path, refused with one line for now
        "loaded = sorted(m for m in sys.modules if m == 'pymunk' or m.startswith('avapp.sim.world'))\n"
        "print(loaded)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60, check=True
    )
    assert result.stdout.strip() == "[]"
