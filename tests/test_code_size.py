"""Code stays readable in small pieces (issue 9): no file over 500 lines, no class over 200, no function over 60,
outside tests. A unit that grows past a limit is split by responsibility, not squeezed."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMITS = {"file": 500, "class": 200, "function": 60}


def _violations() -> list[str]:
    out: list[str] = []
    for top in ("saavn_common", "services", "bench"):
        for p in sorted((ROOT / top).rglob("*.py")):
            src = p.read_text()
            rel = p.relative_to(ROOT)
            if src.count("\n") > LIMITS["file"]:
                out.append(f"{rel}: {src.count(chr(10))} lines")
            for node in ast.walk(ast.parse(src)):
                kind = "class" if isinstance(node, ast.ClassDef) else (
                    "function" if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) else None)
                if kind and node.end_lineno - node.lineno + 1 > LIMITS[kind]:
                    out.append(f"{rel}:{node.lineno} {kind} {node.name}: {node.end_lineno - node.lineno + 1} lines")
    return out


def test_no_file_class_or_function_over_its_limit():
    assert not _violations(), "\n".join(_violations())
