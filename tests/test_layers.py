"""Layers import downward: valun (the command registry) > simulators > services > shared.

Every import statement of every module under shared/, services/, simulators/ and valun/
is read with ast (module-level and function-level alike, ``importlib.import_module`` of a
literal name too) and checked:
- shared/ imports no service, simulator or the command registry;
- services/ import no simulator, except the declared bench entry points below, and each
  of those names in its docstring every simulator module it imports;
- nothing below valun/ imports it, except the declared launcher (`valun up` starts every
  command, so it reads the command registry);
- simulators may use service cores (that is what a simulator is for).
"""
from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

LAYER = {"shared": 0, "services": 1, "simulators": 2, "valun": 3}

# services that may import simulators: benchmarks that need the truth as input; the
# services themselves never do
SIMULATOR_USERS = {
    "services.gcs.bench",             # the mission simulator's m at the search start
    "services.flow_fit.bench",        # synthetic fixes from the sea truth
    "services.drifter_gateway.bench",  # AIS sentences of the simulated drifters
}
# the one module below valun/ that reads the command registry: the supervisor (`valun up`)
REGISTRY_USERS = {"services.supervisor.plan"}


def _modules() -> dict[str, Path]:
    out = {}
    for top in LAYER:
        for p in sorted((REPO / top).rglob("*.py")):
            parts = list(p.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported module, line) of every import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            # `from services import x` imports services.x
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names if a.name != "*"]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.args[0].value, node.lineno))
    return out


def _top(mod: str) -> str:
    return mod.split(".")[0]


def _declared(name: str, allowed: set[str]) -> bool:
    return any(name == a or name.startswith(a + ".") for a in allowed)


def test_imports_point_downward():
    mods = _modules()
    assert {"shared.drift", "shared.mavlink", "shared.render", "valun.cli", "services.gcs.station"} <= set(mods)
    bad = []
    for name, path in mods.items():
        layer = _top(name)
        for mod, line in _imports(name, path):
            target = _top(mod)
            if target not in LAYER:
                continue   # the standard library and third-party packages
            where = f"{path.relative_to(REPO)}:{line} imports {mod}"
            if layer == "shared" and target != "shared":
                bad.append(where)
            elif layer == "services" and target == "simulators" and not _declared(name, SIMULATOR_USERS):
                bad.append(where)
            elif target == "valun" and layer != "valun" and not _declared(name, REGISTRY_USERS):
                bad.append(where)
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_declared_exceptions_are_real_and_say_so():
    mods = _modules()
    for name in SIMULATOR_USERS:
        assert name in mods, f"{name} is declared but does not exist"
        sims = sorted({m for m, _ in _imports(name, mods[name]) if _top(m) == "simulators" and m.count(".") >= 2})
        assert sims, f"{name} imports no simulator: drop it from SIMULATOR_USERS"
        doc = ast.get_docstring(ast.parse(mods[name].read_text())) or ""
        for m in sims:
            assert m in doc or m.rpartition(".")[0] in doc, f"{name}'s docstring does not say it imports {m}"
    for name in REGISTRY_USERS:
        assert any(_declared(m, {name}) for m in mods), f"{name} is declared but does not exist"


def test_the_walker_sees_function_level_and_relative_imports(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("import os\n\ndef f():\n    from simulators.sea import truth\n    import importlib\n"
                 "    importlib.import_module('services.gcs.station')\n\nfrom . import sibling\n")
    got = {m for m, _ in _imports("shared.pkg.m", p)}
    assert {"simulators.sea", "simulators.sea.truth", "services.gcs.station", "shared.pkg", "shared.pkg.sibling"} <= got
