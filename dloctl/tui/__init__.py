"""The terminal UI: ``dloctl run ... ui=tui`` (:mod:`dloctl.tui.app`) and ``dloctl monitor``
(:mod:`dloctl.tui.monitor`, :mod:`dloctl.tui.battery`).

Textual is imported only by the app, monitor, dashboard, plot and help modules; the view model
(:mod:`~dloctl.tui.view`) with its clock measures (:mod:`~dloctl.tui.cycles`: overruns, period
jitter, pauses, active time), the run-directory follower (:mod:`~dloctl.tui.follow`), the text panels
(:mod:`~dloctl.tui.text`), the braille canvas (:mod:`~dloctl.tui.braille`) and the run status
(:mod:`~dloctl.tui.runstatus`) are plain Python, and nothing outside this package imports Textual at
all (tests/test_tui_imports.py checks both).
"""
