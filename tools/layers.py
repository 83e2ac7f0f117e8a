"""The import graph of a package tree: modules and import floors per package, and its cycles.

Floor 0 is a module that imports no other module of the tree; a module's floor is one above
the highest floor it imports (every import counts: at the top, in a function, for typing only).
Prints, per subpackage, its module count and the floors its modules span, then the tree's
floor count and every import cycle (there should be none):

    .venv/bin/python tools/layers.py [--root DIR] [PACKAGE ...]   (default: certify service)
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def module_names(root: Path, package: str) -> dict[str, Path]:
    """Dotted name of every module of ``package`` under ``root`` (``__init__`` as the package)."""
    out: dict[str, Path] = {}
    for file in sorted((root / package).rglob("*.py")):
        parts = list(file.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = file
    return out


def imported(tree: ast.AST, me: str, is_package: bool, known: set[str]) -> set[str]:
    """The modules of ``known`` that a module imports, anywhere in its body."""
    out: set[str] = set()

    def add(name: str) -> None:
        while name and name not in known:  # certify.x.function -> certify.x
            name = name.rpartition(".")[0]
        if name:
            out.add(name)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = me.split(".") if is_package else me.split(".")[:-1]
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for a in node.names:
                add(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base)
    out.discard(me)
    return out


def graph(root: Path, packages: list[str]) -> dict[str, set[str]]:
    """Module -> the modules of the tree it imports. The root package (its lazy public names,
    ``__version__``) is the front door, not a floor; a subpackage ``__init__`` that is only a
    docstring imports nothing and is left out too, so ``from p import m`` counts as m."""
    files: dict[str, Path] = {}
    for p in packages:
        files.update(module_names(root, p))
    known = set(files)
    g: dict[str, set[str]] = {}
    for name, file in files.items():
        tree = ast.parse(file.read_text(encoding="utf-8"))
        g[name] = imported(tree, name, file.name == "__init__.py", known)
    # An empty package __init__ (docstring only) is not a layer: drop it and edges to it.
    empty = {n for n, f in files.items() if f.name == "__init__.py" and not g[n]}
    empty |= set(packages)
    return {n: deps - empty for n, deps in g.items() if n not in empty}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    sys.setrecursionlimit(10_000)

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in g:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def floors(g: dict[str, set[str]]) -> dict[str, int]:
    """Floor of every module; the members of a cycle share one floor."""
    rep = {m: m for m in g}
    for comp in cycles(g):
        for m in comp:
            rep[m] = comp[0]
    memo: dict[str, int] = {}

    def floor(m: str, seen: frozenset[str]) -> int:
        r = rep[m]
        if r in memo:
            return memo[r]
        members = [x for x in g if rep[x] == r]
        deps = {rep[d] for x in members for d in g[x] if d in g} - {r}
        f = 1 + max((floor(d, seen | {r}) for d in deps if d not in seen), default=-1)
        memo[r] = f
        return f

    return {m: floor(m, frozenset()) for m in g}


def package_of(module: str) -> str:
    """``certify.bounds.rkhs`` -> ``certify.bounds``; a top-level module -> its package."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 else parts[0]


def report(root: Path, packages: list[str]) -> int:
    g = graph(root, packages)
    fl = floors(g)
    by_pkg: dict[str, list[str]] = defaultdict(list)
    for m in g:  # a package's own __init__ (service.store: the factory) belongs to it
        own = (root / m.replace(".", "/") / "__init__.py").is_file()
        by_pkg[m if own else package_of(m)].append(m)
    print(f"{'package':24s} {'modules':>7s} {'floors':>7s}  (global floors its modules sit on)")
    for pkg in sorted(by_pkg):
        ms = by_pkg[pkg]
        sub = {m: g[m] & set(ms) for m in ms}
        inner = len(set(floors(sub).values()))
        span = sorted({fl[m] for m in ms})
        print(f"{pkg:24s} {len(ms):7d} {inner:7d}  {span[0]}..{span[-1]}")
    for p in packages:
        mods = [m for m in g if m == p or m.startswith(p + ".")]
        print(f"{p}: {len(mods)} modules on {len({fl[m] for m in mods})} import floors")
    cyc = cycles(g)
    print(f"import cycles: {len(cyc)}")
    for comp in cyc:
        print("  " + " <-> ".join(comp))
    return len(cyc)


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("packages", nargs="*", default=["certify", "service"])
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout (default: this one)")
    a = ap.parse_args()
    report(a.root, a.packages)


if __name__ == "__main__":
    main()
