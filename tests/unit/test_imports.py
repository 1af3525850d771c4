"""The car's process never loads the simulator; main.py names no backend."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_car_process_does_not_load_the_simulator() -> None:
    code = (
        "import sys\n"
        "from avapp.main import main\n"
        "assert main([]) == 2\n"  # the car platform, refused with one line (no course set)
        "loaded = sorted(m for m in sys.modules if m == 'pymunk' or m.startswith('avapp.sim'))\n"
        "assert 'avapp.platform' in sys.modules and 'avapp.drivers.car' in sys.modules\n"
        "print(loaded)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60, check=True
    )
    assert result.stdout.strip() == "[]"


def test_main_imports_no_sim_and_no_device_backend() -> None:
    tree = ast.parse((REPO / "avapp" / "main.py").read_text(encoding="utf-8"))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
    assert not [m for m in imported if m.startswith(("avapp.sim", "avapp.drivers", "pymunk", "serial"))]
