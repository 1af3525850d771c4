"""Nodes that join a run when their config section turns them on.

Each entry names a factory ``"module:function"``, imported only when a run
starts, called as ``function(ctx, devices)`` and returning the nodes to add
(none when its section is off). The stereo obstacles, the degraded modes,
the haptic warning, the top view and the live view join a run this way: a
new one is one line here, nothing central is edited.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from avapp.drivers.nodes import Devices
    from avapp.pipeline.nodes import BuildContext
    from avapp.runtime import Node

AddonFactory = Callable[["BuildContext", "Devices"], "list[Node]"]

# name -> "module:function"; tick order among them is the producers-first order of the runner.
ADDONS: dict[str, str] = {
    "stereo": "avapp.pipeline.stereo:stereo_nodes",
    "degraded": "avapp.safety.degraded:degraded_nodes",
    "haptic": "avapp.safety.haptic:haptic_nodes",
    "view": "avapp.view.nodes:view_nodes",
}


def load_addon(path: str) -> AddonFactory:
    module_name, _, function = path.partition(":")
    factory: AddonFactory = getattr(importlib.import_module(module_name), function)
    return factory


def build_addons(ctx: BuildContext, devices: Devices, table: dict[str, str] | None = None) -> list[Node]:
    """The nodes of every add-on in ``table`` (default ``ADDONS``), in the table's order."""
    nodes: list[Node] = []
    for path in (ADDONS if table is None else table).values():
        nodes.extend(load_addon(path)(ctx, devices))
    return nodes
