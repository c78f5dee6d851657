"""bench/claim.py's evaluation cells as committed files: one `saavn eval --json` output per file, with the command
that made it and the SHA-256 of the checkpoints it read, so a table is rebuilt from a fresh clone without
re-scoring (file modification times, the older cache key, change with every checkout).

A cell is found by what it measured, not by its file name: the command's flags (in any order) and the checkpoints'
contents must match; a request for several envs is served by one file per env or one file for all of them."""

from __future__ import annotations

import hashlib
import json
import os
import shlex
from pathlib import Path


def sha256_of(path: Path | None) -> str | None:
    if path is None:
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def stamp_of(ckpt: Path, attacker: Path | None) -> dict[str, str | None]:
    """What a cell's numbers depend on besides its command line: the bytes of the checkpoints it loads."""
    return {"checkpoint": sha256_of(ckpt), "attacker": sha256_of(attacker)}


def flags_of(command: str) -> tuple[frozenset[tuple[str, str]], list[str]]:
    """A `saavn eval ...` command line as (its flags other than --envs, in no order; its envs)."""
    words = shlex.split(command)
    words = words[2:] if words[:2] == ["saavn", "eval"] else words
    pairs: list[tuple[str, str]] = []
    envs: list[str] = []
    i = 0
    while i < len(words):
        flag = words[i]
        value = words[i + 1] if i + 1 < len(words) and not words[i + 1].startswith("--") else ""
        i += 2 if value else 1
        if flag == "--envs":
            envs = value.split(",")
        else:
            pairs.append((flag, value))
    return frozenset(pairs), envs


def find_cell(cells: Path, command: str, stamp: dict, data_versions: dict | None = None) -> dict | None:
    """The committed result of ``command`` (a `saavn eval --json` output), merged from one or more files, or None
    when some env of it has not been scored with these exact checkpoints. With ``data_versions`` (the tree's
    manifest ``versions``), a cell that records other ones (a tree made by another simulator release) is no hit;
    cells from before saavn eval recorded them count as made with this one."""
    want, envs = flags_of(command)
    found: dict[str, dict] = {}
    base: dict | None = None
    for f in sorted(cells.glob("*.json")) if cells.is_dir() else []:
        d = json.loads(f.read_text())
        if "command" not in d or d.get("sha256") != stamp or flags_of(d["command"])[0] != want:
            continue
        if data_versions is not None and d.get("data_versions", data_versions) != data_versions:
            continue
        for entry in d["envs"]:
            found.setdefault(entry["env"], entry)
        base = base or d
    if base is None or any(e not in found for e in envs):
        return None
    result = {k: v for k, v in base.items() if k not in ("command", "sha256")}
    return {**result, "envs": [found[e] for e in envs]}


def write_cell(path: Path, command: str, stamp: dict, result: dict) -> None:
    """One cell file, written whole or not at all (temporary file, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"command": command, "sha256": stamp, **result}, indent=1))
    os.replace(tmp, path)
