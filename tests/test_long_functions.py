"""benchmarks/long_functions.py: the lengths it reports are ast's def-to-last-line spans (counted here by hand)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType


def _script() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "long_functions.py"
    spec = importlib.util.spec_from_file_location("long_functions", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["long_functions"] = mod  # dataclasses resolve the module of their class
    spec.loader.exec_module(mod)
    return mod


def test_it_reports_functions_methods_and_nested_ones_over_the_limit(tmp_path: Path) -> None:
    lines = ["def short():", "    a = 1", "    return a",                      # 3 lines: not over 5
             "def long():", *["    a = 1"] * 5, "    return a",                  # 7 lines
             "class C:", "    def method(self):", *["        a = 1"] * 6,       # 7 lines
             "def outer():", "    def inner():", *["        a = 1"] * 5, "    return inner"]  # 8 and 6 lines
    (tmp_path / "m.py").write_text("\n".join(lines) + "\n")
    found = _script().long_functions([tmp_path], limit=5)
    assert [(f.name, f.lines) for f in found] == [("outer", 8), ("long", 7), ("C.method", 7), ("outer.<locals>.inner", 6)]  # ties: by line
    assert all(f.path.endswith("m.py") for f in found)


def test_main_prints_the_count_and_the_goal(tmp_path: Path, capsys) -> None:
    (tmp_path / "m.py").write_text("def f():\n    return 1\n")
    assert _script().main([str(tmp_path), "--max", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[0] == "2" and out[0].endswith(" f") and out[-1].startswith("1 functions over 1 lines")
