"""The dependency rule of docs/architecture.md, checked on the source (every import, lazy ones included).

Layers, bottom to top; a module imports only from its own layer or below:

  0 math + config   common/*.py (camera, geometry, tags, scenario, modes, errors, ...)
  1 wire            common/wire/
  2 recording       common/recording/
  3 services        perception_edge/, robot_sim/, control_host/ (independent of each other)
  4 ops             common/ops/
  5 app             common/app/

and no import cycle between modules.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "control_host", "perception_edge", "robot_sim")
SERVICES = ("perception_edge", "robot_sim", "control_host")
LAYERS = ("math", "wire", "recording", "service", "ops", "app")


def layer_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] in SERVICES:
        return "service"
    if len(parts) > 2 or (len(parts) == 2 and (ROOT / "common" / parts[1]).is_dir()):
        sub = parts[1]
        assert sub in ("wire", "recording", "ops", "app"), f"{module}: common/{sub}/ has no layer"
        return sub
    return "math"


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = p
    return out


def imports_of(module: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """Project modules imported by ``module`` anywhere in its source, with the line."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
            names = [
                (f"{base}.{a.name}" if f"{base}.{a.name}" in known else base, node.lineno) for a in node.names
            ]
        else:
            continue
        for name, line in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                out.append((name, line))
    return out


@functools.cache
def _graph() -> dict[str, tuple[tuple[str, int], ...]]:
    mods = modules()
    return {m: tuple(imports_of(m, p, set(mods))) for m, p in mods.items()}


def graph() -> dict[str, list[tuple[str, int]]]:
    """module -> [(imported project module, line)] (a fresh copy: the tests below add edges to it)."""
    return {m: list(d) for m, d in _graph().items()}


def violations(g: dict[str, list[tuple[str, int]]]) -> list[str]:
    bad = []
    for mod, deps in g.items():
        here = layer_of(mod)
        for dep, line in deps:
            there = layer_of(dep)
            if LAYERS.index(there) > LAYERS.index(here):
                bad.append(f"{mod}:{line} imports {dep}: {here} must not import {there} (upward)")
            top, dtop = mod.split(".")[0], dep.split(".")[0]
            if here == there == "service" and top != dtop:
                bad.append(f"{mod}:{line} imports {dep}: services never import each other")
    return bad


def cycles(g: dict[str, list[tuple[str, int]]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w, _ in g.get(v, ()):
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

    for v in g:
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_upward_and_services_are_independent():
    bad = violations(graph())
    assert not bad, "dependency rule (docs/architecture.md) broken:\n" + "\n".join(bad)


def test_no_import_cycles():
    found = cycles(graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_check_sees_every_package_and_layer():
    g = graph()
    assert {layer_of(m) for m in g} == set(LAYERS)
    assert sum(len(d) for d in g.values()) > 200  # the graph is really read (lazy imports included)


@pytest.mark.parametrize(
    "module, dep, reason",
    [
        ("perception_edge.service", "control_host.core", "services never import each other"),
        ("robot_sim.sim", "control_host.mpc.solver", "services never import each other"),
        ("common.recording.report", "perception_edge.render", "recording must not import service"),
        ("common.recording.bag", "common.app.launch", "recording must not import app"),
        ("common.geometry", "common.wire.keys", "math must not import wire"),
        ("common.ops.netcheck", "common.app.launch", "ops must not import app"),
    ],
)
def test_the_rule_rejects_a_forbidden_import(module, dep, reason):
    g = graph()
    g[module] = [*g[module], (dep, 1)]
    assert any(reason in v and v.startswith(f"{module}:1 ") for v in violations(g))


def test_the_cycle_check_finds_a_cycle():
    g = graph()
    g["control_host.mpc.solver"] = [*g["control_host.mpc.solver"], ("control_host.core", 1)]
    assert any("control_host.core" in c and "control_host.mpc.solver" in c for c in cycles(g))
