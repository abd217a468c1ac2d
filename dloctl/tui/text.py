"""The text panels of a trial as Rich ``Text``: errors, timing, stability, grippers, status line.

Pure functions of a :class:`~dloctl.tui.view.TrialView`; no Textual here, so they are tested directly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from rich.text import Text

from dloctl.tui.view import OVERRUN_FLAG, PHASES, TrialView, num

__all__ = [
    "POINT_STYLES", "MEAN_STYLE", "MAX_STYLE", "point_style", "fmt", "fmt_rate", "errors_text", "timing_text",
    "stability_text", "grippers_text", "status_text", "STATE_STYLES", "PANELS_HELP", "period_lines", "jacobian_line",
]

POINT_STYLES = ("dodger_blue1", "dark_orange", "green3", "orchid", "gold1", "turquoise2", "salmon1", "purple")
MEAN_STYLE = "bold white"
MAX_STYLE = "red1"
STATE_STYLES = {
    "waiting": "grey70", "running": "bold green", "paused": "bold yellow", "holding": "bold yellow",
    "converged": "bold green", "not converged": "bold dark_orange", "safety stop": "bold red",
    "interrupted": "bold dark_orange", "error": "bold red", "stopping": "bold yellow",
}


# What the panels' words mean: appended to the key help of the live app and of the monitor.
PANELS_HELP = """\
What the panels say
 stability  σ_min: smallest singular value of the Jacobian's
            scaled force/moment block; the supervisor stops
            the trial below its threshold.
            fold h: the fold guard's margin (0 at a fold, where
            the cable would snap to another shape). free: the
            guard left the step alone; ascent: it added a step
            the markers do not feel, to raise h; BARRIER: h is
            below controller.fold_zone and the guard's barrier
            bent the step against the markers' motion so that
            h falls no faster than it allows (trace
            fold_barrier). A barrier that holds the error still
            for fold_release_s releases the guard.
            cosine: between the markers' predicted and measured
            motion over the loop's window (1: as predicted; -:
            too little motion in the window to tell).
            Jacobian (jacobian=adaptive): the learned
            correction's weight, the step's trust factor,
            PROBING while trust is below 1 (smaller steps).
            map (controller.response): τ, the model map's
            error its window of readings shows; w, the
            learned map's weight (LEARNED above 0); n,
            readings in the window.
 timing     period, overruns (clock=realtime): a cycle that
            ended after the next one's start is an overrun;
            flagged on the status line when one occurs.
 status     timeout in: active (unpaused) time left; a pause is
            shaded in the error plot and not counted as held.
 shapes     markers (●) and goal points (○) in the colours of
            their error curves."""


def point_style(i: int) -> str:
    return POINT_STYLES[i % len(POINT_STYLES)]


def fmt(value: Any, spec: str = ".3f", unit: str = "") -> str:
    """``value`` formatted, ``-`` when missing or NaN."""
    v = num(value)
    return "-" if not math.isfinite(v) else f"{v:{spec}}{unit}"


def _bar(value: float, limit: float, width: int = 10) -> Text:
    """A fill bar of ``value`` / ``limit``: green below 80 %, yellow up to the limit, red at it."""
    frac = 0.0 if not (math.isfinite(value) and limit > 0) else min(max(value / limit, 0.0), 1.0)
    n = round(frac * width)
    style = "green" if frac < 0.8 else "yellow" if frac < 0.999 else "red"
    return Text.assemble(("█" * n, style), ("░" * (width - n), "grey35"))


def errors_text(view: TrialView) -> Text:
    """Current error per control point [mm], mean, max, initial mean and the gain K."""
    t = Text(no_wrap=True, overflow="ellipsis")
    setup = view.setup
    marker_s = (setup.marker_s if setup is not None else None) or []
    for i, e in enumerate(view.current_errors_mm()):
        s = f"s {marker_s[i]:.3f} m" if i < len(marker_s) else ""
        t.append(f"p{i:<2d}", point_style(i))
        t.append(f" {s:11s}{fmt(e, '9.3f')} mm\n")
    t.append("mean", MEAN_STYLE)
    t.append(f" {fmt(view.last_good(view.mean_mm), '8.3f')} mm ")
    t.append("max", MAX_STYLE)
    t.append(f" {fmt(view.last_good(view.max_mm), '8.3f')} mm\n")
    initial = fmt(setup.initial_mean_error_mm if setup is not None else None, ".1f")
    t.append(f"initial {initial} mm  tol {fmt(view.tolerance_mm, '.3g')} mm\n")
    bounds = (setup.gain_bounds if setup is not None else None) or [math.nan, math.nan]
    t.append(f"K {fmt(view.gain, '.3g')}  [{fmt(bounds[0], '.3g')}, {fmt(bounds[1], '.3g')}]")
    return t


def fmt_rate(hz: float) -> str:
    """A rate [Hz] in Hz below 1 kHz, in kHz (3 digits) above; ``-`` when NaN."""
    v = num(hz)
    if not math.isfinite(v):
        return "- Hz"
    return f"{v / 1e3:.3g} kHz" if v >= 1e3 else f"{v:.0f} Hz"


def timing_text(view: TrialView, compact: bool = False) -> Text:
    """Two rates, named for what they measure: ``wall`` iterations per second of wall time (how fast
    the trial runs), ``compute`` 1000 / median compute time of a shape step (the controller without the
    robot); then the mean time of each phase [ms], one a line (``compact``: two a line)."""
    t = Text(no_wrap=True, overflow="ellipsis")
    t.append(f"wall {fmt(view.wall_rate_hz(), '.0f')} cyc/s", "bold")
    t.append("  compute ")
    t.append(fmt_rate(view.compute_rate_hz()), "bold")
    t.append("\n")
    for line in period_lines(view):
        t.append_text(line)
        t.append("\n")
    phases = view.phase_ms()
    for k, name in enumerate(PHASES):
        cell = f"{name:11s}{fmt(phases[name], '6.2f')} ms"
        if compact:
            cell = f"{name:10s}{fmt(phases[name], '6.2f')} ms" + ("  " if k % 2 == 0 else "\n")
        else:
            cell += "\n"
        t.append(cell, "bold" if name == "cycle" else "")
    t.rstrip()
    return t


def period_lines(view: TrialView) -> list[Text]:
    """Under a wall clock (``clock=realtime``), the measured period over the window [ms] (mean ± standard
    deviation, largest deviation from dt_s) and the overruns of the whole trial, red while they occur
    (within the window), yellow once they have; nothing under ``clock=sim`` (every period is dt_s)."""
    watch = view.periods
    if watch.cycles == 0 or (view.setup.clock if view.setup is not None else "sim") == "sim":
        return []
    mean, std, dev = watch.spread_ms(view.dt_s)
    period = Text(f"period {fmt(mean, '.2f')} ± {fmt(std, '.2f')} ms  max off {fmt(dev, '.1f')} ms",
                  "bold yellow" if watch.jitter_flagged(view.dt_s) else "")
    share = 100.0 * watch.overruns / watch.cycles
    style = "bold red" if watch.recent_overruns else "yellow" if watch.overruns else "green"
    overruns = Text(f"overruns {watch.overruns} of {watch.cycles} ({share:.1f} %)", style)
    return [period, overruns]


def jacobian_line(view: TrialView) -> Text | None:
    """The adaptive Jacobian's status this cycle (trace ``jacobian_status``): the learned correction's
    weight, the step's trust factor and whether it is probing; else the map from the loop's own motion
    (trace ``response``, controller.response): the model map's error τ its window shows, the learned
    map's weight (0: eq. (2) on the model's Jacobian) and the readings in the window; None for neither."""
    status = view.jacobian_status()
    if not status:
        resp = view.response_status()
        if not resp:
            return None
        w = num(resp.get("weight"))
        t = Text(f"map        τ {fmt(resp.get('tau'), '.3f')}  w {fmt(w, '.2f')}  n {resp.get('samples', 0)}")
        if math.isfinite(w) and w > 0.0:
            t.append("  LEARNED", "bold cyan")
        return t
    t = Text(f"Jacobian   w {fmt(status.get('weight'), '.2f')}  trust {fmt(status.get('trust'), '.2f')}")
    if status.get("probing"):
        t.append("  PROBING", "bold yellow")
    return t


def stability_text(view: TrialView) -> Text:
    """σ_min of the stability monitor against its threshold (the supervisor stops below it), and the
    fold margin h with what the fold guard did to the last step (free, ascent, barrier); the live cosine
    of the predicted and measured marker motion; the adaptive Jacobian's status when it observes."""
    t = Text(no_wrap=True, overflow="ellipsis")
    threshold = num(view.setup.sigma_threshold if view.setup is not None else None)
    sigma = view.last_good(view.sigma_min)
    held = "" if view.record is None or not view.record.held else \
        "  (paused)" if view.status()[0] == "paused" else "  (held)"
    t.append(f"σ_min      {fmt(sigma, '.3e')}{held}\n")
    t.append(f"threshold  {fmt(threshold, '.3e')}\n")
    if math.isfinite(sigma) and math.isfinite(threshold) and threshold > 0:
        ratio = sigma / threshold
        t.append(f"margin     ×{ratio:.3g}  ")
        t.append("OK" if ratio >= 10 else "LOW" if ratio >= 1 else "BELOW", "green" if ratio >= 10 else "bold red")
    else:
        t.append("margin     -")
    h = view.last_good(view.fold_margin)
    t.append(f"\nfold h     {fmt(h, '.4f')}  ")
    if math.isfinite(h):
        word, style = {"barrier": ("BARRIER", "bold red"), "ascent": ("ascent", "yellow")}.get(view.fold_state, ("free", "green"))
        t.append(word, style)
    t.append(f"\ncosine     {fmt(view.cosine, '.3f')}")
    if not math.isfinite(view.cosine) and view.last_cosine is not None:
        t.append(f"  (last {view.last_cosine[0]:.3f} at it {view.last_cosine[1]})", "grey70")
    if (line := jacobian_line(view)) is not None:
        t.append("\n")
        t.append_text(line)
    return t


def grippers_text(view: TrialView, compact: bool = False) -> Text:
    """Per arm: position [mm] and commanded |v| [mm/s], |ω| [rad/s] against the supervisor's limits
    (``compact``: two lines per arm, the fill bars left out)."""
    t = Text(no_wrap=True, overflow="ellipsis")
    r = view.record
    setup = view.setup
    vmax = num(setup.max_speed_m_s if setup is not None else None)
    wmax = num(setup.max_angular_speed_rad_s if setup is not None else None)
    grippers = (r.grippers if r is not None else None) or []
    commands = (r.commands if r is not None else None) or []
    if not grippers:
        t.append("-")
    for i, g in enumerate(grippers):
        p = [num(v) * 1e3 for v in g[:3]]
        t.append(f"arm {i} ", "bold")
        t.append("p (" + ", ".join(fmt(v, "6.1f") for v in p) + ") mm\n")
        cmd = np.array([num(v) for v in commands[i]]) if i < len(commands) else np.full(6, np.nan)
        v, w = float(np.linalg.norm(cmd[:3])), float(np.linalg.norm(cmd[3:6]))
        if compact:
            t.append(f" |v| {fmt(v * 1e3, '.1f')}/{fmt(vmax * 1e3, '.0f')} mm/s  |ω| {fmt(w, '.3f')}/{fmt(wmax, '.2f')} rad/s\n")
            continue
        t.append(f" |v| {fmt(v * 1e3, '6.1f')} mm/s  ")
        t.append_text(_bar(v, vmax, 8))
        t.append(f" / {fmt(vmax * 1e3, '.0f')} mm/s\n")
        t.append(f" |ω| {fmt(w, '6.3f')} rad/s ")
        t.append_text(_bar(w, wmax, 8))
        t.append(f" / {fmt(wmax, '.2f')} rad/s\n")
    t.rstrip()
    return t


def status_text(view: TrialView, state: str | None = None, detail: str | None = None) -> Text:
    """The status line: state (and why), then warnings; ``state``/``detail`` override the view's."""
    s, d = view.status()
    state = state or s
    detail = d if detail is None else detail
    t = Text(overflow="fold")  # wraps on a narrow terminal (the dashboard gives it up to 3 rows)
    t.append(f" {state.upper()} ", STATE_STYLES.get(state, "bold") + " reverse")
    if detail:
        t.append(f" {detail}")
    t.append(f"   it {view.iterations}  t {fmt(view.time_s.values[-1] if len(view.time_s) else math.nan, '.2f')} s")
    remaining = view.remaining_s()
    if not view.finished and math.isfinite(remaining):
        t.append(f"  timeout in {max(remaining, 0.0):.1f} s")
    for flag in view.flags():
        t.append("  ")
        t.append(flag, "bold red" if flag.startswith(OVERRUN_FLAG) and view.periods.recent_overruns else "yellow")
    if view.pauses.cycles:
        t.append(f"  paused {view.pauses.cycles} cycles", "grey70")
    if view.events:
        t.append(f"  last event: {view.events[-1]}", "grey70")
    return t
