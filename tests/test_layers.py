"""The allowed imports of the library, so the one-way data flow stays one-way.

The library is a stack of packages (``LAYERS``, lowest first). A module may import modules of
its own package and of lower layers only; two packages on one layer (the report and the SDK)
never import each other. Every import counts: at the top, inside a function, or for type
checking only. Between modules the import graph has no cycle, in the library and in the service.
The library never imports the service (but for the CLI's ``serve``), and the service's store and
named errors never import an HTTP framework. The graph is the one ``tools/layers.py`` prints.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

_spec = importlib.util.spec_from_file_location("_layers_tool", ROOT / "tools" / "layers.py")
assert _spec is not None and _spec.loader is not None
layers = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = layers
_spec.loader.exec_module(layers)

#: Lowest first; the top level of ``certify`` (the pipeline, the CLI, the demo, replay, the
#: settings, the Dask runner) is the last layer. The controller knows nothing of the GP: model
#: and control are siblings; the statement (spec, certificate) sits on both the bounds and the
#: controller; the report, the SDK and the exported code are views of a statement, side by side.
LAYERS: tuple[frozenset[str], ...] = (
    frozenset({"certify.base"}),
    frozenset({"certify.model", "certify.control"}),
    frozenset({"certify.bounds"}),
    frozenset({"certify.statement"}),
    frozenset({"certify.report", "certify.sdk", "certify.export"}),
    frozenset({"certify"}),
)
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}
SUBPACKAGES = sorted(LAYER.keys() - {"certify"})

GRAPH = layers.graph(ROOT, ["certify", "service"])
MODULES = sorted(m for m in GRAPH if m.startswith("certify."))


def imports_of(path: Path) -> set[str]:
    """Every module name a file imports, anywhere (``from a import b``: ``a`` and ``a.b``)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def test_every_package_has_a_layer() -> None:
    found = {"certify." + p.parent.name for p in (ROOT / "certify").glob("*/__init__.py")} | {
        "certify"
    }
    assert found == set(LAYER)
    assert {layers.package_of(m) for m in MODULES} <= set(LAYER)


@pytest.mark.parametrize("package", SUBPACKAGES)
def test_every_subpackage_says_what_it_owns(package: str) -> None:
    """A docstring (what the package owns, what it may import) and nothing else: no re-exports."""
    tree = ast.parse((ROOT / package.replace(".", "/") / "__init__.py").read_text("utf-8"))
    assert ast.get_docstring(tree), f"{package} has no docstring"
    assert "import" in (ast.get_docstring(tree) or "").lower(), f"{package}: say what it may import"
    assert len(tree.body) == 1, f"{package}/__init__.py holds more than its docstring"


@pytest.mark.parametrize("module", MODULES)
def test_imports_go_down_only(module: str) -> None:
    mine = layers.package_of(module)
    for target in GRAPH[module]:
        if module != "certify.cli_commands":  # `certify serve` starts the service
            assert not target.startswith("service"), f"{module} imports the service ({target})"
        if not target.startswith("certify."):
            continue
        theirs = layers.package_of(target)
        if theirs == mine:
            continue
        assert LAYER[theirs] < LAYER[mine], (
            f"{module} ({mine}, layer {LAYER[mine]}) imports {target} "
            f"({theirs}, layer {LAYER[theirs]})"
        )


def test_no_import_cycles() -> None:
    assert layers.cycles(GRAPH) == []


def test_the_store_backends_sit_below_the_factory() -> None:
    """``service.store.base`` never imports a backend; a backend imports the base, never
    another backend; only the factory (``service.store``) knows every backend."""
    backends = {"service.store.sqlite", "service.store.postgres", "service.store.pglocal"}
    assert not GRAPH["service.store.base"] & (backends | {"service.store"})
    for backend in backends:
        assert not GRAPH[backend] & (backends | {"service.store"}), backend
    assert {"service.store.sqlite", "service.store.postgres"} <= GRAPH["service.store"]


def test_the_graph_sees_every_module() -> None:
    """The AST walk resolves the import forms the code uses (a regression guard of the tool)."""
    assert "certify.base.errors" in GRAPH["certify.bounds.montecarlo"]
    assert (
        "certify.statement.attest"
        in GRAPH["certify.statement.certificate"] | GRAPH["certify.pipeline"]
    )
    assert len(MODULES) == len(list((ROOT / "certify").rglob("*.py"))) - 1 - len(SUBPACKAGES)


STORE = [
    "store/__init__",
    "store/base",
    "store/records",
    "store/schema",
    "store/urls",
    "store/sqlite",
    "store/postgres",
    "store/pglocal",
]


@pytest.mark.parametrize("module", [*STORE, "errors", "settings", "jobs", "run", "executors"])
def test_service_core_is_free_of_http_types(module: str) -> None:
    names = imports_of(ROOT / "service" / f"{module}.py")
    http = {n for n in names if n.split(".")[0] in ("fastapi", "starlette")}
    assert not http, f"service.{module} imports {sorted(http)}"
    if module in (*STORE, "errors"):
        assert "service.problems" not in names


def test_the_package_re_exports_its_entry_points() -> None:
    import certify

    assert set(certify.__all__) == {"__version__", *certify._EXPORTS}
    for name in certify._EXPORTS:
        assert getattr(certify, name) is not None, name
    from certify.pipeline import certify as entry

    assert certify.certify is entry
