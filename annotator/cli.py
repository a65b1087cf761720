"""The ``annotator`` command line: one console script, one module per sub-command.

Each module in ``annotator/commands/`` defines ``register(subparsers)``, which adds its parser
and sets ``func=run`` through ``set_defaults``. Modules are found automatically, so adding a
sub-command means adding one file. ``serve`` is the browser app's own (``annotator.app``): this
module joins the two front ends, which never import each other.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from typing import Sequence

from . import commands
from ._stop import STOP
from .app import register_serve
from .core.errors import AnnotatorError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="annotator",
        description="LiDAR semantic annotation with reflectivity calibration and SAM prompts.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    registers = {"serve": register_serve}
    for info in pkgutil.iter_modules(commands.__path__):
        if not info.name.startswith("_"):
            registers[info.name] = importlib.import_module(f"{commands.__name__}.{info.name}").register
    for name in sorted(registers):  # in name order, as --help lists them
        registers[name](subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run one sub-command; user errors print one line and exit with code 2.

    ``serve`` takes SIGINT and SIGTERM as a stop request (``annotator._stop``); the other
    commands see them as ``KeyboardInterrupt`` (exit 130).
    """
    STOP.install()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        if args.command != "serve":
            STOP.to_default()
        return int(args.func(args) or 0)
    except AnnotatorError as exc:
        print(f"annotator: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("annotator: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
