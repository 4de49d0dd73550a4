"""The ``robustloc`` command: a thin dispatcher over functions (STYLE §8).

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``,
which adds its parser and sets ``func=run`` where ``run(args) -> int``. Known errors
(:class:`robustloc.errors.RobustlocError`) become one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from robustloc import __version__
from robustloc.errors import RobustlocError

# subcommand modules, in the order they are listed by --help
COMMAND_MODULES = (
    "robustloc.demo",          # demo
    "robustloc.service.cli",   # serve, replay, router, view
    "robustloc.sim.cli",       # sim
    "robustloc.sim.compare",   # compare
    "robustloc.bridges.cli",   # bridge udp, bridge vision
    "robustloc.client",        # client
    "robustloc.export",        # export
    "robustloc.schemas",       # schemas
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robustloc", description="robustloc: active bearing-only source "
                                     "localisation (GTSAM graph, optimal-design planner, MAVLink over Zenoh)")
    parser.add_argument("--version", action="version", version=f"robustloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except RobustlocError as exc:
        print(f"robustloc {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
