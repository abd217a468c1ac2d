"""Transitional name of :mod:`dloctl.commands.bag` (``dloctl export``, ``dloctl replay``).

The commands moved to the commands layer (docs/architecture.md); this module stays only while tests
import the old name (tests/test_bag_replay.py, test_bag_sink.py, test_bag_errors.py). Its one import is
the one exception of .importlinter's layers contract that names it; delete both together.
"""

from __future__ import annotations

from dloctl.commands.bag import EXPORT_USAGE, REPLAY_USAGE, compare, export_main, replay_main

__all__ = ["export_main", "replay_main", "compare", "EXPORT_USAGE", "REPLAY_USAGE"]
