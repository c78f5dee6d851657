"""Services import saavn_common (and the standard library / third-party packages), never each other nor the
application (``services/app``: the CLI and launcher above them, which may import their options)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SERVICES = Path(__file__).resolve().parent.parent / "services"
NAMES = sorted(p.name for p in SERVICES.iterdir() if p.is_dir() and (p / "__init__.py").exists() and p.name != "app")


def _imports(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append(("." * node.level + (node.module or ""), node.lineno))
    return out


@pytest.mark.parametrize("service", NAMES)
def test_a_service_imports_only_saavn_common_and_itself(service):
    assert {"sim_worker", "learner", "evaluator"} <= set(NAMES)
    bad = []
    for py in sorted((SERVICES / service).rglob("*.py")):
        for mod, line in _imports(py):
            if mod.startswith("..") or (mod.split(".")[0] == "services" and not mod.startswith(f"services.{service}")):
                bad.append(f"{py.relative_to(SERVICES.parent)}:{line} imports {mod}")
    assert not bad, "\n".join(bad)
