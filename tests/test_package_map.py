"""The package map (docs/architecture.md) holds: who may import whom, read from the source with ast."""

from __future__ import annotations

import ast
from pathlib import Path

from support import ROOT

LIBRARIES = ("bus_schema", "geodesy", "devices")        # shared libraries: import none of ours but each other
PRODUCT = ("bus_schema", "geodesy", "devices", "services", "simulator", "bench", "tools")


def _imports(path: Path) -> list[tuple[str, tuple[str, ...], int]]:
    """(module, imported names, line) for every import of ``path``, relative ones made absolute."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(alias.name, (), node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([module] if module else []))
            out.append((module, tuple(alias.name for alias in node.names), node.lineno))
    return out


def _files(top: str):
    yield from sorted((ROOT / top).rglob("*.py"))


def test_services_meet_only_on_the_bus():
    """No file under services/X imports services/Y (Y not X, not common)."""
    bad = []
    for path in _files("services"):
        own = path.relative_to(ROOT / "services").parts[0]
        for module, _, line in _imports(path):
            parts = module.split(".")
            if parts[0] == "services" and len(parts) > 1 and parts[1] not in (own, "common"):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not bad, bad


def test_the_simulator_imports_no_service_and_bench_no_tests():
    bad = []
    for top, forbidden in (("simulator", lambda p: p[0] == "services" and p[1:2] != ["common"]),
                           ("bench", lambda p: p[0] in ("tests", "support", "conftest")),
                           ("tools", lambda p: p[0] in ("tests", "support", "conftest"))):
        for path in _files(top):
            for module, _, line in _imports(path):
                if forbidden(module.split(".")):
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    for top in LIBRARIES:
        for path in _files(top):
            for module, _, line in _imports(path):
                if module.split(".")[0] in ("services", "simulator", "bench", "tools", "tests"):
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not bad, bad


def test_nothing_imports_a_private_name_of_another_module():
    bad = []
    for top in PRODUCT:
        for path in _files(top):
            for module, names, line in _imports(path):
                private = [n for n in names if n.startswith("_") and not n.startswith("__")]
                if private:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {private} from {module}")
    assert not bad, bad
