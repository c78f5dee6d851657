"""The ``saavn`` console script. Each area registers its own sub-commands (see docs/architecture.md)."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from saavn_common.errors import UserError

# Modules exposing ``register(subparsers)``; imported lazily-enough (at parser build) and in this order.
COMMAND_MODULES = [
    "services.app.data_cli",
    "services.app.env_cli",
    "services.app.train_cli",
    "services.app.report",
    "services.app.bus_cli",
    "services.app.bus_tail",
    "services.app.cluster_cli",
    "services.app.join",
    "services.app.config_cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="saavn", description="Sound Adversarial Audio-Visual Navigation")
    parser.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING, ...)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # area not built yet in this checkout
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except PermissionError as exc:
        print(f"error: {exc.filename or 'a file'}: permission denied", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
