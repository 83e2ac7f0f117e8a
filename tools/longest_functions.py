"""The longest functions and modules of the library and the service.

Issue 11 reported the longest function before and after its refactor; issue 22 limits them.
A function's length counts its lines from its first decorator (or ``def``) to its last line; a
module's, all its lines. Prints the N longest functions and every module over the module limit;
``--check`` exits non-zero when a function or a module is over its limit:

    .venv/bin/python tools/longest_functions.py [--top 10] [--check]
        [--max-function 80] [--max-module 700] [DIR ...]
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _files(paths: list[Path]) -> list[Path]:
    return [f for path in paths for f in sorted(path.rglob("*.py"))]


def _where(file: Path) -> str:
    return str(file.relative_to(ROOT)) if file.is_relative_to(ROOT) else str(file)


def lengths(paths: list[Path]) -> list[tuple[int, str]]:
    """(lines, "file:line name") of every function, longest first."""
    out = []
    for file in _files(paths):
        tree = ast.parse(file.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                n = (node.end_lineno or node.lineno) - first + 1
                out.append((n, f"{_where(file)}:{node.lineno} {node.name}"))
    return sorted(out, reverse=True)


def module_lengths(paths: list[Path]) -> list[tuple[int, str]]:
    """(lines, file) of every module, longest first."""
    out = [(len(f.read_text(encoding="utf-8").splitlines()), _where(f)) for f in _files(paths)]
    return sorted(out, reverse=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("dirs", nargs="*", default=["certify", "service"])
    ap.add_argument("--top", type=int, default=10, help="functions listed (default 10)")
    ap.add_argument("--max-function", type=int, default=80, help="lines (default 80)")
    ap.add_argument("--max-module", type=int, default=700, help="lines (default 700)")
    ap.add_argument("--check", action="store_true", help="exit 1 when over a limit")
    a = ap.parse_args()
    paths = [Path(d) if Path(d).is_absolute() else ROOT / d for d in a.dirs]
    functions = lengths(paths)
    modules = module_lengths(paths)
    print(f"longest functions (limit {a.max_function} lines):")
    for n, where in functions[: a.top]:
        print(f"{n:5d}  {where}")
    long_functions = [f for f in functions if f[0] > a.max_function]
    long_modules = [m for m in modules if m[0] > a.max_module]
    print(f"functions over {a.max_function} lines: {len(long_functions)} of {len(functions)}")
    print(f"modules over {a.max_module} lines: {len(long_modules)} of {len(modules)}")
    for n, where in long_modules:
        print(f"{n:5d}  {where}")
    if a.check and (long_functions or long_modules):
        sys.exit(1)


if __name__ == "__main__":
    main()
