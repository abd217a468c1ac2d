"""Transitional name of :mod:`dloctl.commands.mocap` (``dloctl mocap serve``, ``dloctl capture-target``).

The commands moved to the commands layer (docs/architecture.md); this module stays only while
tests/test_optitrack_perception.py imports the old name. Its one import is the one exception of
.importlinter's layers contract that names it; delete both together.
"""

from __future__ import annotations

from dloctl.commands.mocap import capture_points, capture_target_main, mocap_main

__all__ = ["mocap_main", "capture_target_main", "capture_points"]
