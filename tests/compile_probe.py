"""Runs ``dloctl run`` in the interpreter that executes this file, with a listener on numba's compile
events (numba.core.event; a load from the cache is not one), and marks when a real-time (not
simulated-clock) trial opens its devices. Usage: ``python compile_probe.py OUT.json run <overrides>``;
OUT.json gets the exit code, the compilations before and after the devices opened, and the t = 0
searches cycle 0 of the real-time trial ran. Used by tests/test_install.py (a fresh venv, an empty cache).
"""

import json
import sys

import numba.core.event as ev

seen: list[tuple[str, bool]] = []
opened: list[bool] = []


class Listener(ev.Listener):
    def on_start(self, event):
        seen.append((str(event.data.get("dispatcher")), bool(opened)))

    def on_end(self, event):
        pass


ev.register("numba:compile", Listener())

from dloctl.cli import main  # noqa: E402  (after the listener: the imports may compile)
from dloctl.estimation.start import CandidateSearch  # noqa: E402
from dloctl.loop import runner  # noqa: E402
from dloctl.loop.step import ShapeStep  # noqa: E402

original = runner.Trial._open_plugins


def marked(self):
    if str(getattr(self.cfg.clock, "value", self.cfg.clock)) != "sim":
        opened.append(True)
    return original(self)


runner.Trial._open_plugins = marked
searches, cycle0 = [0], []
search, step = CandidateSearch.initialize, ShapeStep.__call__


def counted(self, *a, **k):
    searches[0] += 1
    return search(self, *a, **k)


def stepped(self, st, *a, **k):
    n = searches[0]
    out = step(self, st, *a, **k)
    if st.k == 0 and opened:
        cycle0.append(searches[0] - n)
    return out


CandidateSearch.initialize, ShapeStep.__call__ = counted, stepped
try:
    code = main(sys.argv[2:])
except SystemExit as e:
    code = e.code
with open(sys.argv[1], "w") as f:
    json.dump({"code": code, "before": [d for d, o in seen if not o], "after": [d for d, o in seen if o],
               "opened": bool(opened), "cycle0_searches": cycle0}, f)
