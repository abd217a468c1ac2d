"""The run files' consumers outside the sweep read them through the typed readers (issue 25): the
Motive emulator's replay of a run's markers (``dloctl mocap serve --run``), the benchmarks that read
sweeps' summaries and traces, and the sinks, which the loop hands a ``RunSetup``.

The references are the files as written here (RunWriter: the run writer every trial uses), so every
expected value is known exactly; no timing enters (the replay's clock is replaced)."""

from __future__ import annotations

import importlib.util
import io
import math
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from dloctl.commands.mocap import run_source
from dloctl.errors import ConfigError
from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary
from dloctl.loop.runfiles import check_trial_dir, trace_records
from dloctl.loop.sinks import ConsoleSink, RunWriter
from dloctl.natnet import server

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _bench(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _setup(seed: int = 3) -> RunSetup:
    return RunSetup("steel_cable", "biarm", seed, 2, [0.25, 0.5, 0.75], 3, [[0.1, 0.0, 0.0]] * 3, [[0.1, 0.0, 0.01]] * 3,
                    12.5, 1.0, 0.01, "/tmp/run", 1e-3, 0.1, 0.5, [0.01, 1.0], 0.8)


def _record(k: int) -> IterationRecord:
    markers = [[0.1 * k, 0.0, 0.0], [0.1 * k, 1.0, 0.0], [0.1 * k, 2.0, 0.0]]
    return IterationRecord(k, 0.5 * k, 0.03 * k, [1.0, 2.0, 3.0], 2.0, 3.0, [0.0] * 12, [0.0] * 12, [[0.0] * 6] * 2,
                           [[0.0] * 6] * 2, [[0.0] * 6] * 2, 1e-2, math.nan, 0.1, markers=markers, frame_seq=k,
                           period_s=0.01, overrun=k == 2, command_latency_ms=2.0 + k, frame_age_s=0.001)


def _summary(seed: int, final: float, **kw: Any) -> TrialSummary:
    return TrialSummary("converged" if final < 1 else "not_converged", "", 4, final, final + 1, 12.5, None, 0.04, 1.0,
                        object="steel_cable", task="biarm", seed=seed, **kw)


def _write_trial(d: Path, seed: int, final: float, n: int = 4, **kw: Any) -> Path:
    w = RunWriter(d)
    w.on_start(_setup(seed))
    for k in range(n):
        w.on_iteration(_record(k))
    w.on_end(_summary(seed, final, **kw))
    return d


class _Clock:
    """A stand-in for time.perf_counter: the test sets the time [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_the_replay_of_a_run_plays_its_records_markers_at_their_times(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """run_source (the file, as `dloctl mocap serve --run` reads it) and replay_source (typed records) give
    the same frames: the records' markers at time_s from the first call, linear in between (records 0.5 s
    apart), looping."""
    run = _write_trial(tmp_path / "run", 0, 0.5)
    records = trace_records(check_trial_dir(run).rows)
    clock = _Clock()
    monkeypatch.setattr(server.time, "perf_counter", clock)
    from_file, typed = run_source(run), server.replay_source(records, "run")
    for dt, k in ((0.0, 0.0), (0.25, 0.5), (1.0, 2.0), (1.5 + 0.5, 1.0)):  # 1.5 s is the span: 2.0 s loops to 0.5 s
        clock.t = 100.0 + dt
        want = (1 - k % 1) * np.array(_record(int(k)).markers) + (k % 1) * np.array(_record(int(k) + 1).markers)
        np.testing.assert_allclose(from_file(), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(typed(), want, rtol=0, atol=1e-12)


def test_a_replay_without_markers_names_the_source(tmp_path: Path) -> None:
    rec = _record(0)
    rec.markers = []
    with pytest.raises(ConfigError, match="run x has no markers of a consistent shape"):
        server.replay_source([rec], "run x")
    (tmp_path / "trace.jsonl").write_text('{"iteration": 0, "time_s": 0.0, "markers": [[0, 0]]}\n[1, 2]\n')
    with pytest.raises(ConfigError, match=r"trace.jsonl is not a dloctl trace"):
        run_source(tmp_path)


def test_the_console_sink_prints_the_typed_setup() -> None:
    out = io.StringIO()
    ConsoleSink(out).on_start(_setup(7))
    assert out.getvalue() == ("dloctl: steel_cable / biarm seed 7: 3 markers, initial mean error 12.5 mm"
                              " -> run dir /tmp/run\n")


def test_the_robustness_benchmarks_read_typed_summaries(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """bench_robustness.figures and robustness_why read the summaries through read_summary: a corrupt
    one is named and left out, NaN errors count as not below 1 mm, NaN cosines are left out."""
    sweep = tmp_path / "sweep"
    _write_trial(sweep / "trial_s0", 0, 0.5, mean_cosine=0.9, snaps=0)
    _write_trial(sweep / "trial_s1", 1, 4.0, mean_cosine=0.3, snaps=2, best_mean_error_mm=2.5,
                 estimated_model={"stiffness_scale": 4.0})
    _write_trial(sweep / "trial_s2", 2, math.nan, snaps=None)
    (sweep / "trial_s3").mkdir()
    (sweep / "trial_s3" / "summary.json").write_text('{"status": "converged"}')
    figs = _bench("bench_robustness").figures(sweep)
    assert "skipped" in capsys.readouterr().out
    assert (figs["trials"], figs["below_1mm"], figs["failed"], figs["snaps"]) == (3, 1, 1, 2)
    assert figs["cosine_mean"] == pytest.approx(0.6) and figs["worst_final_mm"] == 4.0
    why = _bench("robustness_why")
    rows = why.sweep_rows(sweep)
    assert [s.seed for s in rows] == [0, 1, 2]
    assert why.why(rows[1]) == "snapped x2; at bound: stiffness_scale; cosine 0.30"
    assert [s.seed for s in rows if not s.final_mean_error_mm < 1.0] == [1, 2]


def test_bench_battery_finals_and_the_figure_read_typed_summaries(tmp_path: Path) -> None:
    """finals: None for a NaN final error (two sweeps compare with ==); whole_shape_figure: seed order."""
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    _write_trial(out / "trial_s1", 1, 0.5)
    _write_trial(out / "trial_s0", 0, math.nan)
    assert _bench("bench_battery").finals(out) == {"trial_s0": None, "trial_s1": 0.5}
    shapes = _bench("whole_shape_figure").trials(out)
    assert [s.seed for s in shapes] == [0, 1] and isinstance(shapes[0], TrialSummary)


def test_bench_hil_reads_a_trial_typed(tmp_path: Path) -> None:
    """bench_hil.trial_figures from typed records: cycle 0 left out, one overrun (cycle 2), the
    latencies of the frames' first cycles (2 + k ms, k = 1..3), dt from the setup."""
    trial = _write_trial(tmp_path / "trial_s0", 0, 0.5)
    figs = _bench("bench_hil").trial_figures(trial, tmp_path / "no_twin")
    assert (figs["status"], figs["cycles"], figs["overruns"], figs["new_frame_cycles"]) == ("converged", 4, 1, 3)
    assert figs["frame_to_command_from_exposure_p50_ms"] == pytest.approx(4.0)
    assert figs["period_median_ms"] == pytest.approx(10.0) and figs["joined_cycles"] == 0
