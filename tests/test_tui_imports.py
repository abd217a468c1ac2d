"""Import contract: no module outside dloctl/tui imports Textual (harlequin checks the same through
``sys.modules``). Run in a fresh interpreter, so what this test process has imported does not count."""

from __future__ import annotations

import subprocess
import sys
import textwrap

CHECK = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    from importlib.metadata import entry_points

    import dloctl
    for name in ("dloctl.rod", "dloctl.loop.runner", "dloctl.loop.sinks", "dloctl.cli"):
        importlib.import_module(name)
    # every other core module (not a __main__: importing one runs its command), and every installed
    # plugin of every group, the way the registry loads them
    for mod in pkgutil.walk_packages(dloctl.__path__, "dloctl."):
        if not mod.name.startswith("dloctl.tui") and not mod.name.endswith("__main__"):
            importlib.import_module(mod.name)
    groups = ("dloctl.perception", "dloctl.estimator", "dloctl.jacobian", "dloctl.robot")
    loaded = [ep.load() for g in groups for ep in entry_points(group=g)]
    assert loaded, "no plugins installed?"
    # the TUI's pure parts (view model, clock measures, file follower, text panels, braille canvas,
    # run status) are Textual-free too
    for name in ("dloctl.tui", "dloctl.tui.view", "dloctl.tui.cycles", "dloctl.tui.follow", "dloctl.tui.text",
                 "dloctl.tui.braille", "dloctl.tui.runstatus"):
        importlib.import_module(name)
    leaked = sorted(m for m in sys.modules if m == "textual" or m.startswith("textual."))
    print("LEAKED" if leaked else "CLEAN", len(loaded), leaked[:5])
    """
)


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_nothing_outside_the_tui_imports_textual() -> None:
    out = _run(CHECK)
    assert out.startswith("CLEAN"), out


def test_the_check_sees_textual_when_it_is_imported() -> None:
    """The control: importing the app does pull Textual in, so a clean result above means something."""
    control = CHECK.replace("leaked = sorted(", "import dloctl.tui.app\nleaked = sorted(")
    out = _run(control)
    assert out.startswith("LEAKED"), out
