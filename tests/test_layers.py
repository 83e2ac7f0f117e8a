"""The allowed import layers of the library, so the one-way data flow stays one-way.

A module may import only modules of lower layers (every import counts: at the top, inside a
function, or for type checking only). The library never imports the service (but for the CLI's
``serve``), and the service's store and named errors never import an HTTP framework.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Lowest first. Foundations, then the mathematics, then the results and the certificate,
#: then the one entry point, then the shells (SDK, demo, the report, CLI). The report is a view
#: of a certificate: above it (and the safe-HTML builder, which imports only the standard
#: library), below the CLI.
LAYERS: tuple[frozenset[str], ...] = (
    frozenset({"errors", "arrays", "stats", "gaussian"}),
    frozenset({"userfiles", "jsonio", "stack", "splitdot", "runstats", "xrule"}),
    frozenset(
        {
            "canonical",
            "deadline",
            "grid",
            "gp",
            "keys",
            "funnel",
            "systems",
            "confseq",
            "derivatives",
        }
    ),
    frozenset({"spec_ranges"}),
    frozenset({"spec", "montecarlo", "simulate", "attest", "fieldlaw", "subsets"}),
    frozenset({"bounds", "config", "plots", "daskrun", "sdk_core", "weightspace", "sequential"}),
    frozenset({"kacrice", "fastposterior"}),
    frozenset({"boxstatement"}),
    frozenset({"certificate", "diagnostics", "_client_async", "_client_sync"}),
    frozenset({"pipeline", "client"}),
    frozenset({"demo", "replay"}),
    frozenset({"html", "report_figures"}),
    frozenset({"report_fields"}),
    frozenset({"report_sections"}),
    frozenset({"report"}),
    frozenset({"cli"}),
)
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}


def imports_of(path: Path) -> set[str]:
    """Top-level package names and ``certify.<module>`` names a file imports, anywhere."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "certify":  # from certify import attest, __version__
                out.update(f"certify.{a.name}" for a in node.names)
            else:
                out.add(node.module)
    return out


def certify_modules() -> list[str]:
    return sorted(p.stem for p in (ROOT / "certify").glob("*.py") if p.stem != "__init__")


def test_every_module_has_a_layer() -> None:
    assert set(certify_modules()) == set(LAYER)


@pytest.mark.parametrize("module", certify_modules())
def test_imports_go_down_only(module: str) -> None:
    mine = LAYER[module]
    for name in imports_of(ROOT / "certify" / f"{module}.py"):
        top = name.split(".")[0]
        if module != "cli":  # `certify serve` starts the service: the CLI is a shell over both
            assert top != "service", f"certify.{module} imports the service ({name})"
        if top != "certify" or name.count(".") == 0:
            continue
        target = name.split(".")[1]
        if target not in LAYER:  # certify.__version__ and the like: the package root
            continue
        assert LAYER[target] < mine, (
            f"certify.{module} (layer {mine}) imports {name} (layer {LAYER[target]})"
        )


@pytest.mark.parametrize("module", ["store", "errors", "settings", "jobs"])
def test_service_core_is_free_of_http_types(module: str) -> None:
    names = imports_of(ROOT / "service" / f"{module}.py")
    http = {n for n in names if n.split(".")[0] in ("fastapi", "starlette")}
    assert not http, f"service.{module} imports {sorted(http)}"
    if module in ("store", "errors"):
        assert "service.problems" not in names


def test_the_package_re_exports_its_entry_points() -> None:
    import certify

    assert set(certify.__all__) == {"__version__", *certify._EXPORTS}
    for name in certify._EXPORTS:
        assert getattr(certify, name) is not None, name
    from certify.pipeline import certify as entry

    assert certify.certify is entry
