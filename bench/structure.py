"""The tree's structure, measured from the code (docs/architecture.md quotes it): the module import graph of
``saavn_common`` and ``services`` (every import, also those inside functions), its cycles, and imports that go the
wrong way between the layers (library -> services / application, service -> another service or the application).

    python bench/structure.py            # the numbers and every offending import
    python bench/structure.py --json

Layers, bottom up: ``saavn_common`` (the library: bus, data, env, rl, ...), the three services
(``services/{learner,sim_worker,evaluator}``), the application (``services/app``: the CLI, the launcher, reports).
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
TOPS = ("saavn_common", "services")
SERVICES = ("learner", "sim_worker", "evaluator")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for top in TOPS for p in sorted((ROOT / top).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(name: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """(imported module, line) for every import in the file, relative ones resolved; ``from pkg import sub``
    counts as an import of the submodule when ``pkg.sub`` is a module of the tree."""
    is_pkg = path.name == "__init__.py"
    pkg = name if is_pkg else name.rsplit(".", 1)[0]
    out: list[tuple[str, int]] = []
    tree = ast.parse(path.read_text(), str(path))
    typing_only = {id(n) for blk in ast.walk(tree) if isinstance(blk, ast.If) and _is_type_checking(blk.test)
                   for stmt in blk.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue  # `if TYPE_CHECKING:` imports are for annotations: never run, no load-order dependency
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in known]
            out += [(s, node.lineno) for s in subs] or [(target, node.lineno)]
    return out


def graph() -> tuple[nx.DiGraph, dict[tuple[str, str], int]]:
    mods = modules()
    known = set(mods)
    g, lines = nx.DiGraph(), {}
    g.add_nodes_from(known)
    for name, path in mods.items():
        for target, line in imports_of(name, path, known):
            while target and target not in known:  # `import a.b.c` of a non-module name: its nearest module
                target = target.rpartition(".")[0]
            if target and target != name:
                g.add_edge(name, target)
                lines.setdefault((name, target), line)
    return g, lines


def layer(mod: str) -> str:
    parts = mod.split(".")
    if parts[0] == "saavn_common":
        return "library"
    if len(parts) > 1 and parts[1] == "app":
        return "application"
    return f"service:{parts[1]}" if len(parts) > 1 else "services"


def wrong_way(g: nx.DiGraph, lines: dict) -> list[str]:
    """Imports against the layering: the library imports no service and no application module; a service
    imports no other service and not the application."""
    bad = []
    for a, b in g.edges:
        la, lb = layer(a), layer(b)
        if lb == "services":
            continue  # the namespace package itself
        if la == "library" and lb != "library":
            bad.append((a, b))
        elif la.startswith("service:") and (lb == "application" or (lb.startswith("service:") and lb != la)):
            bad.append((a, b))
    return [f"{a} -> {b} ({a.replace('.', '/')}.py:{lines[(a, b)]})" for a, b in sorted(bad)]


def cycles(g: nx.DiGraph) -> list[list[str]]:
    """Groups of modules that import each other (directly or round a loop), package ``__init__`` re-exports
    left out (importing ``pkg.mod`` runs ``pkg/__init__`` by Python's rules, not by the author's choice)."""
    h = g.copy()
    h.remove_edges_from([(a, b) for a, b in g.edges if b == a.rpartition(".")[0] or a == b.rpartition(".")[0]])
    return sorted(sorted(c) for c in nx.strongly_connected_components(h) if len(c) > 1)


def measure() -> dict:
    g, lines = graph()
    return {"modules": g.number_of_nodes(), "imports": g.number_of_edges(), "cycles": cycles(g),
            "wrong_way": wrong_way(g, lines)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    m = measure()
    if args.json:
        print(json.dumps(m, indent=1))
        return 0
    print(f"modules {m['modules']}, imports {m['imports']}, import cycles {len(m['cycles'])}, "
          f"wrong-way imports {len(m['wrong_way'])}")
    for c in m["cycles"]:
        print("  cycle:", " <-> ".join(c))
    for w in m["wrong_way"]:
        print("  wrong way:", w)
    return 0


if __name__ == "__main__":
    sys.exit(main())
