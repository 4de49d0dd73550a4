"""The ``robustloc`` command: a thin dispatcher over functions (STYLE §8).

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``,
which adds its parser and sets ``func=run`` where ``run(args) -> int``. Known errors
(:class:`robustloc.errors.RobustlocError`) become one line on stderr and exit code 1, and
so do command lines a parser refuses (:class:`OneLineParser`; ``--help`` is argparse's).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from robustloc import __version__
from robustloc.errors import ConfigError, RobustlocError, UsageError

#: subcommand modules, in the order they are listed by --help: (module, its commands, the
#: extra that installs what it imports beyond the daemon's dependencies)
COMMAND_MODULES = (
    ("robustloc.demo", ("demo",), "demo"),
    ("robustloc.service.cli", ("serve", "replay", "router", "view"), None),
    ("robustloc.sim.cli", ("sim",), "demo"),
    ("robustloc.sim.compare", ("compare",), "demo"),
    ("robustloc.bridges.cli", ("bridge",), "vision"),
    ("robustloc.client", ("client",), None),
    ("robustloc.export", ("export",), None),
    ("robustloc.schemas", ("schemas",), "demo"),
)
#: third-party modules of the extras: a command that needs a missing one says which extra to install
OPTIONAL_MODULES = {"cv2": "vision", "matplotlib": "demo", "tqdm": "demo"}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose refusals raise :class:`UsageError` (one line, exit 1, by
    :func:`main`) instead of printing the usage and exiting 2; its subparsers are too."""

    def error(self, message: str):   # argparse: must not return
        raise UsageError(message, self.prog)


def _not_installed(sub, commands: tuple[str, ...], extra: str, missing: str) -> None:
    """Register ``commands`` as ones that only say what to install."""
    why = f"needs {missing}: pip install 'robustloc[{extra}]'"

    def refuse(args: argparse.Namespace) -> int:
        raise ConfigError(why)

    for cmd in commands:
        # no option prefix: every argument (flags too) is taken as text, then refused
        p = sub.add_parser(cmd, help=f"(not installed: {why})", add_help=False, prefix_chars="\0")
        p.add_argument("rest", nargs="*")
        p.set_defaults(func=refuse)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="robustloc", description="robustloc: active bearing-only source "
                                     "localisation (GTSAM graph, optimal-design planner, MAVLink over Zenoh)")
    parser.add_argument("--version", action="version", version=f"robustloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, commands, extra in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top not in OPTIONAL_MODULES:
                raise
            _not_installed(sub, commands, extra or OPTIONAL_MODULES[top], top)
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:   # named after the command they were given to, not the dispatcher
            command = getattr(args, "command", None)
            raise UsageError(f"unrecognized arguments: {' '.join(extra)}",
                             f"robustloc {command}" if command else "robustloc")
    except UsageError as exc:
        print(f"{exc.prog}: error: {exc} (see {exc.prog} --help)", file=sys.stderr)
        return 1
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
    except BrokenPipeError:   # `robustloc replay J | head`: the reader left; no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # nor at exit's flush
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
