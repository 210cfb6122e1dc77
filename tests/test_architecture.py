"""The module graph: no import cycles (function-level imports included) and every package above what it imports.

The layers are those of ``docs/architecture.md``; a package may import only packages of a lower layer.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"cmrl_ti": "cmrl_ti", "cli": "cmrl_ti.cli", "dashboard": "cmrl_ti.dashboard"}
"""Source folder -> the package it installs as."""

LAYERS = {
    "fileio": 0, "progress": 0, "runtime": 0, "viz": 0,
    "config": 1,
    "sim": 2,
    "task": 3, "baselines": 3,
    "represent": 4,
    "agent": 5,
    "evaluate": 6, "deploy": 6,
    "train": 7, "dashboard": 7,
    "bench": 8,
    "cli": 9,
}
"""Top-level part of ``cmrl_ti`` -> layer (``docs/architecture.md``)."""


def modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package ``__init__``)."""
    out = {}
    for folder, package in SOURCES.items():
        for f in sorted((ROOT / folder).rglob("*.py")):
            parts = [p for p in f.relative_to(ROOT / folder).with_suffix("").parts if p != "__init__"]
            if folder == "cmrl_ti" and parts and parts[0] in ("cli", "dashboard"):
                continue
            out[".".join([package, *parts])] = (f, f.name == "__init__.py")
    return out


@functools.cache
def import_graph() -> nx.DiGraph:
    """Every import anywhere in a module's body (top level, functions, ``TYPE_CHECKING`` blocks) as an edge."""
    mods = modules()

    def resolve(name: str) -> str | None:
        for prefix, package in (("cli", "cmrl_ti.cli"), ("dashboard", "cmrl_ti.dashboard")):
            if name == prefix or name.startswith(prefix + "."):
                name = package + name[len(prefix):]
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = nx.DiGraph()
    for name, (path, is_pkg) in mods.items():
        graph.add_node(name)
        package = name if is_pkg else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package
                    for _ in range(node.level - 1):
                        up = up.rpartition(".")[0]
                    base = f"{up}.{node.module}" if node.module else up
                targets = [base, *(f"{base}.{a.name}" for a in node.names)]
            else:
                continue
            for target in targets:
                dep = resolve(target)
                if dep and dep != name and not (mods[dep][1] and name.startswith(dep + ".")):
                    graph.add_edge(name, dep)
    return graph


def _layer(module: str) -> tuple[str, int]:
    part = module.split(".")[1] if "." in module else "cmrl_ti"
    return part, LAYERS.get(part, -1)


def test_the_graph_sees_function_level_imports():
    graph = import_graph()
    assert graph.has_edge("cmrl_ti.cli.cmd_eval", "cmrl_ti.evaluate.protocol")  # imported inside run()
    assert graph.has_edge("cmrl_ti.agent.base", "cmrl_ti.agent.actor")  # inside the "actor" factory


def test_no_import_cycles():
    cycles = list(nx.simple_cycles(import_graph()))
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c + c[:1]) for c in cycles[:5])


def test_every_top_level_part_has_a_layer():
    parts = {_layer(m)[0] for m in import_graph().nodes} - {"cmrl_ti"}
    assert parts <= set(LAYERS), f"add {sorted(parts - set(LAYERS))} to LAYERS and docs/architecture.md"


@pytest.mark.parametrize("part", sorted(LAYERS))
def test_imports_only_go_down_the_layers(part):
    bad = []
    for a, b in import_graph().edges:
        (pa, la), (pb, lb) = _layer(a), _layer(b)
        if pa == part and pb != pa and pb != "cmrl_ti" and not lb < la:
            bad.append(f"{a} -> {b}")
    assert not bad, f"{part} (layer {LAYERS[part]}) imports a package at its layer or above: {bad}"
