"""The join bundle of ``saavn up --listen HOST:PORT``: one owner-only JSON file (``RUN_DIR/join.json``) with the
router's address, the run id, the data preset, and (unless the run is ``--insecure``) the run CA's certificate with
the *sim worker's* certificate and private key, so a joined process can be a worker and nothing else (the router's
access list binds what the ``sim_worker`` identity may do). Whoever holds it can feed chunks to the run until its
CA is replaced: copy it privately. ``saavn join`` (join.py) reads it."""

from __future__ import annotations

import json
import os
from pathlib import Path

from saavn_common.atomic import atomic_write_text
from saavn_common.bus.certs import CA_FILE
from saavn_common.bus.keys import check_id
from saavn_common.bus.session import check_endpoint
from saavn_common.errors import UserError

FORMAT = "saavn-join/1"
ROLE = "sim_worker"


def parse_listen(value: str) -> tuple[str, int]:
    """``HOST:PORT`` (an address the other machines reach: not a wildcard) -> (host, port); UserError otherwise."""
    host, sep, port = value.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"--listen {value!r}: expected HOST:PORT, e.g. 10.0.0.5:7447")
    if host in ("0.0.0.0", "::", "*"):
        raise UserError(f"--listen {value!r}: name the address the workers' machines reach (the router's certificate "
                        "carries it, and the join bundle gives it to them), not a wildcard")
    return host, int(port)


def router_listen(listen: str | None) -> tuple[tuple[str, ...], list[str]]:
    """(extra router-certificate hosts, extra router flags) for `saavn up --listen` (nothing without it)."""
    if not listen:
        return (), []
    host, port = parse_listen(listen)
    return (host,), ["--listen", f"tcp/{host}:{port}"]


def write_bundle(run_dir: Path, run_id: str, endpoint: str, certs: Path | None, data_preset: str) -> Path:
    """``RUN_DIR/join.json`` (owner-only) for ``saavn join``."""
    bundle = {"format": FORMAT, "run_id": run_id, "endpoint": endpoint, "data_preset": data_preset,
              "secure": certs is not None}
    if certs is not None:
        bundle["ca"] = (certs / CA_FILE).read_text()
        bundle["cert"] = (certs / f"{ROLE}.crt").read_text()
        bundle["key"] = (certs / f"{ROLE}.key").read_text()
    path = Path(run_dir) / "join.json"
    atomic_write_text(path, json.dumps(bundle, indent=1))
    os.chmod(path, 0o600)
    return path


def read_bundle(path: Path) -> dict:
    """The bundle, checked: one UserError line for a file that is not one."""
    try:
        bundle = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: no such join bundle (saavn up --listen HOST:PORT writes RUN_DIR/join.json)") from None
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: not a readable join bundle ({exc})") from None
    if not isinstance(bundle, dict) or bundle.get("format") != FORMAT:
        raise UserError(f"{path}: not a saavn join bundle (format {FORMAT!r} expected)")
    missing = [k for k in ("run_id", "endpoint", "data_preset", "secure") if k not in bundle]
    if bundle.get("secure"):
        missing += [k for k in ("ca", "cert", "key") if not str(bundle.get(k, "")).startswith("-----BEGIN")]
    if missing:
        raise UserError(f"{path}: join bundle lacks {', '.join(missing)}")
    try:
        check_id(bundle["run_id"], "run id")
        check_endpoint(bundle["endpoint"])
    except Exception as exc:
        raise UserError(f"{path}: {exc}") from None
    return bundle


def install_certs(bundle: dict, directory: Path) -> Path:
    """The worker's certificate set from the bundle, in an owner-only directory (``--certs`` of the workers)."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    for name, key in ((CA_FILE, "ca"), (f"{ROLE}.crt", "cert"), (f"{ROLE}.key", "key")):
        atomic_write_text(directory / name, bundle[key])
        os.chmod(directory / name, 0o600)
    return directory
