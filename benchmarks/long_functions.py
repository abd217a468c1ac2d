"""Functions longer than a screen: every function and method in the given trees over ``--max`` lines.

    python benchmarks/long_functions.py                 # dloctl/, over 80 lines
    python benchmarks/long_functions.py --max 60 dloctl plugins

A function's length is its ``def`` line to its last line (``ast``'s ``lineno`` .. ``end_lineno``,
decorators excluded, docstring and blank lines included: what a reader scrolls through). Nested
functions count on their own and inside their parent. The figure it prints is the count and the list,
longest first, with the reference it is compared with: the ~80-line limit of issue 25 ("no core
function over ~80 lines"). Exit 0 always: this measures, it does not gate.
"""

from __future__ import annotations

import argparse
import ast
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["LongFunction", "long_functions", "main"]

LIMIT_LINES = 80  # issue 25: "no core function over ~80 lines"


@dataclass(frozen=True)
class LongFunction:
    """One function over the limit: its file, qualified name (``Class.method``, ``outer.<locals>.inner``),
    first line and length [lines]."""

    path: str
    name: str
    line: int
    lines: int


def _walk(node: ast.AST, prefix: str, path: str, limit: int, out: list[LongFunction]) -> None:
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
            name = f"{prefix}{child.name}"
            length = (child.end_lineno or child.lineno) - child.lineno + 1
            if length > limit:
                out.append(LongFunction(path, name, child.lineno, length))
            _walk(child, f"{name}.<locals>.", path, limit, out)
        elif isinstance(child, ast.ClassDef):
            _walk(child, f"{prefix}{child.name}.", path, limit, out)
        else:
            _walk(child, prefix, path, limit, out)


def long_functions(roots: list[Path], limit: int = LIMIT_LINES) -> list[LongFunction]:
    """Every function in the ``.py`` files under ``roots`` longer than ``limit`` lines, longest first."""
    out: list[LongFunction] = []
    for root in roots:
        files = [root] if root.is_file() else sorted(root.rglob("*.py"))
        for f in files:
            tree = ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
            _walk(tree, "", str(f), limit, out)
    return sorted(out, key=lambda fn: (-fn.lines, fn.path, fn.line))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("roots", nargs="*", type=Path, default=[Path("dloctl")])
    ap.add_argument("--max", type=int, default=LIMIT_LINES, help="report functions longer than this [lines]")
    ns = ap.parse_args(argv)
    found = long_functions(ns.roots, ns.max)
    for fn in found:
        print(f"{fn.lines:5d}  {fn.path}:{fn.line}  {fn.name}")
    print(f"{len(found)} functions over {ns.max} lines in {', '.join(map(str, ns.roots))} "
          f"(reference, issue 25's goal: 0 functions over ~{LIMIT_LINES} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
