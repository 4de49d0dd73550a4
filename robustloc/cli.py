"""The ``robustloc`` command: a thin dispatcher over functions (STYLE §8).

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``,
which adds its parser and sets ``func=run`` where ``run(args) -> int``. Known errors
(:class:`robustloc.errors.RobustlocError`) become one line on stderr and exit code 1, and
so do command lines a parser refuses (:class:`OneLineParser`; ``--help`` is argparse's).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import os
import sys
from typing import Any, NamedTuple

from robustloc import __version__
from robustloc.errors import ConfigError, RobustlocError, UsageError

class CommandModule(NamedTuple):
    """A module that registers subcommands (``register(subparsers)``)."""

    module: str
    lines: dict[str, str]   #: each of its commands and its line in ``robustloc --help``
    #: the extra its import needs beyond the daemon's dependencies, and that extra's modules it
    #: imports (looked for, not imported, to list the command); a command that needs an extra
    #: only for some of its work, like ``bridge vision``, says so when it comes to it
    extra: str | None = None
    needs: tuple[str, ...] = ()


#: the subcommands, in the order --help lists them. Only the module of the command given is
#: imported (``robustloc --help`` imports none): a command pays for its own dependencies, not
#: for every command's (docs/performance.md).
COMMAND_MODULES = (
    CommandModule("robustloc.demo", {"demo": "SITL rover + service on loopback Zenoh: the paper-2016 mission"},
                  "demo", ("tqdm", "cv2")),
    CommandModule("robustloc.service.cli", {
        "serve": "run the estimation service (the daemon)",
        "router": "a Zenoh router (zenohd's runtime, for hosts without zenohd)",
        "view": "live view in Foxglove of a running service (subscribes over Zenoh)",
        "replay": "recompute the estimates of a journal offline and print them"}),
    CommandModule("robustloc.sim.cli", {"sim": "run the SITL rover (MAVLink 2, ArduPilot Rover behaviour)"}),
    CommandModule("robustloc.sim.compare", {"compare": "Monte Carlo comparison of design criteria (paper Fig. 1)"},
                  "demo", ("tqdm",)),
    CommandModule("robustloc.bridges.cli", {"bridge": "wire-format bridges (MAVLink UDP/TCP router, camera -> "
                                                      "bearing)"}),
    CommandModule("robustloc.client", {"client": "talk to a running service over Zenoh: status, estimate, watch, "
                                                 "config, mission"}),
    CommandModule("robustloc.export", {"export": "a journal as CSV (estimates), MCAP (estimates, bearings, plans, "
                                                 "odometry) or TUM trajectories (each vehicle, the source)"}),
    CommandModule("robustloc.schemas", {"schemas": "write the JSON Schemas of every payload (docs/schemas/)"}),
)
#: third-party modules of the extras: a command that needs a missing one says which extra to install
OPTIONAL_MODULES = {"cv2": "vision", "matplotlib": "demo", "tqdm": "demo"}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose refusals raise :class:`UsageError` (one line, exit 1, by
    :func:`main`) instead of printing the usage and exiting 2; its subparsers are too."""

    def error(self, message: str):   # argparse: must not return
        raise UsageError(message, self.prog)


class _Command(OneLineParser):
    """A subcommand as the dispatcher lists it: when argparse hands it the command's arguments
    it imports the command's module, has it register its parsers, and parses with the real
    one, so the command line is refused, helped or run as that parser does."""

    def __init__(self, *, command: str, source: CommandModule, parent: str, **kwargs: Any) -> None:
        super().__init__(add_help=False, **kwargs)
        self.command, self.source, self.parent = command, source, parent

    def parse_known_args(self, args=None, namespace=None):
        sub = OneLineParser(prog=self.parent).add_subparsers(dest="command")
        try:
            module = importlib.import_module(self.source.module)
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top not in OPTIONAL_MODULES:
                raise
            _not_installed(sub, self.command, self.source.extra or OPTIONAL_MODULES[top], top)
        else:
            module.register(sub)
        return sub.choices[self.command].parse_known_args(args, namespace)


def _not_installed(sub, command: str, extra: str, missing: str) -> None:
    """Register ``command`` as one that only says what to install."""
    why = _needs(extra, missing)

    def refuse(args: argparse.Namespace) -> int:
        raise ConfigError(why)

    # no option prefix: every argument (flags too) is taken as text, then refused
    p = sub.add_parser(command, add_help=False, prefix_chars="\0")
    p.add_argument("rest", nargs="*")
    p.set_defaults(func=refuse)


def _needs(extra: str, missing: str) -> str:
    return f"needs {missing}: pip install 'robustloc[{extra}]'"


def _first_missing(modules: tuple[str, ...]) -> str | None:
    """The first of ``modules`` that is not installed (looked for, not imported)."""
    for name in modules:
        try:
            if importlib.util.find_spec(name) is None:
                return name
        except (ImportError, ValueError):   # an import hook's refusal; a module set to None
            return name
    return None


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="robustloc", description="robustloc: active bearing-only source "
                                     "localisation (GTSAM graph, optimal-design planner, MAVLink over Zenoh)")
    parser.add_argument("--version", action="version", version=f"robustloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Command)
    for source in COMMAND_MODULES:
        missing = _first_missing(source.needs)
        for command, line in source.lines.items():
            sub.add_parser(command, command=command, source=source, parent=parser.prog,
                           help=line if missing is None else f"(not installed: {_needs(source.extra, missing)})")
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
