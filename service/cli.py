"""``robustloc serve``, ``replay``, ``view`` and ``router``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import threading
import tomllib
import time
from pathlib import Path
from typing import Any

from robustloc.bridges import keys
from robustloc.bridges.zenoh_session import (
    add_zenoh_arguments,
    describe,
    make_config,
    open_session,
    settings_from_args,
)
from robustloc.errors import ConfigError, RobustlocError
from robustloc.service import sdnotify
from robustloc.service.config import RUNTIME_KEYS, ServiceConfig, load_config
from robustloc.service.config_toml import to_toml
from robustloc.service.daemon import Service
from robustloc.service.export import Replayed, replay_journal, sigma_max
from robustloc.service.journal import check_single_writer, open_existing
from robustloc.service.recovery import journaled_estimator_config, past_heading_limit
from robustloc.service.vehicles import Mission
from robustloc.service.api import health_gist, health_text
from robustloc.service.foxglove import FAN_CANDIDATES, add_foxglove_arguments, run_view, view_from_args
from robustloc.service.foxglove import layout as foxglove_layout
from robustloc.service.foxglove import subscribe as subscribe_view
from robustloc.signals import restore_signals, stop_on_signals

log = logging.getLogger(__name__)

WAIT_REPORT = 5.0   # s between "waiting for the heartbeat of ..." lines while a vehicle is not heard
#: a restore's EXTEND_TIMEOUT_USEC, in the restore's report intervals: how long a replay may
#: go without a report (one event that long) before systemd takes it for hung
RESTORE_EXTEND = 6


def add_common(p: argparse.ArgumentParser, max_steps_help: str = "steps per vehicle (0 = unlimited)") -> None:
    """The planner's flags serve and demo share; ``max_steps_help``: what --max-steps means there."""
    p.add_argument("--criterion", help="decision rule, as compare --strategies: e.g. posterior-d, lookahead-d, "
                                       "uncertainty-d, identification-d, straight")
    p.add_argument("--candidates", type=int, help="candidate headings per plan (default 360)")
    p.add_argument("--estimator", choices=("graph", "implicit"), help="estimator (default graph)")
    p.add_argument("--max-steps", type=int, dest="max_steps", help=max_steps_help)
    p.add_argument("--no-guard", action="store_const", const=False, dest="guard", help="turn the trap guard off")


def add_allow_unknown(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-unknown", action="store_true", dest="allow_unknown",
                   help="warn about unknown sections and keys of --config instead of refusing them")


def register(sub: Any) -> None:
    p = sub.add_parser("serve")
    p.add_argument("--config", help="service TOML file (every key has a default: docs/configuration.md, "
                                    "--print-config)")
    defaults = ServiceConfig()
    p.add_argument("--journal", help=f"SQLite journal path (default {defaults.journal})")
    p.add_argument("--vehicle", type=int, action="append", dest="vehicles",
                   help=f"vehicle system id (repeatable; default {', '.join(map(str, defaults.vehicles))})")
    p.add_argument("--prefix", help="Zenoh key prefix (default robustloc)")
    p.add_argument("--scenario", help="noise-model preset or TOML (default paper-2016)")
    p.add_argument("--lag", type=int, help="fixed-lag window of the graph, updates (default 5)")
    p.add_argument("--signing-key", dest="signing_key", help="MAVLink 2 key file (mode 0600)")
    p.add_argument("--tlog-dir", dest="tlog_dir", metavar="DIR",
                   help="record each vehicle's MAVLink traffic to DIR/vehicle-<id>.tlog (MAVProxy's format)")
    p.add_argument("--print-config", action="store_true",
                   help="print the configuration (defaults, then --config, then these flags) as TOML and exit")
    p.add_argument("--bearing-key", dest="bearing_key", metavar="FILE",
                   help="refuse bearings without an HMAC by this key file (as --signing-key; "
                        "{vehicle} in the path: one key per vehicle)")
    add_allow_unknown(p)
    add_common(p)
    add_zenoh_arguments(p)
    add_foxglove_arguments(p)
    p.set_defaults(func=run_serve)

    r = sub.add_parser("router")
    r.add_argument("--config", dest="zenoh_config", metavar="FILE",
                   help="zenoh JSON5 config in router mode (service/examples/zenoh-router.json5)")
    add_zenoh_arguments(r, modes=("router",))
    r.set_defaults(func=run_router)

    v = sub.add_parser("view")
    v.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="Zenoh key prefix (default robustloc)")
    v.add_argument("--print-layout", action="store_true",
                   help="print the Foxglove layout of these channels as JSON and exit (docs/foxglove-layout.json)")
    add_foxglove_arguments(v)
    add_zenoh_arguments(v)
    v.set_defaults(func=run_view_command)

    r = sub.add_parser("replay")
    r.add_argument("journal", help="journal file written by serve/demo")
    r.add_argument("--config", help="service TOML file the journal was written with (noise model)")
    add_allow_unknown(r)
    r.add_argument("--every", type=int, default=None,
                   help="print every N-th estimate and the last (default 10 for the table, 1 with --json)")
    r.add_argument("--json", action="store_true",
                   help="print one JSON object per line, for every estimate unless --every N is given")
    r.set_defaults(func=run_replay)



def _overrides(args: argparse.Namespace, names: tuple[str, ...]) -> dict[str, Any]:
    out = {}
    for n in names:
        v = getattr(args, n, None)
        if v is not None:
            out[n] = tuple(v) if isinstance(v, list) else v
    return out


def run_serve(args: argparse.Namespace) -> int:

    over = _overrides(args, ("journal", "vehicles", "prefix", "scenario", "signing_key", "bearing_key", "criterion",
                             "candidates", "estimator", "max_steps", "guard", "lag"))
    if args.zenoh_listen:
        over["zenoh_listen"] = tuple(args.zenoh_listen)
    if args.zenoh_connect:
        over["zenoh_connect"] = tuple(args.zenoh_connect)
    if args.zenoh_config:
        over["zenoh_config"] = args.zenoh_config
    if args.zenoh_mode != "peer":
        over["zenoh_mode"] = args.zenoh_mode
    if args.zenoh_multicast_scouting:
        over["zenoh_multicast_scouting"] = True
    config = with_readable_scenario(load_config(args.config, over, allow_unknown=args.allow_unknown))
    wants_view = args.foxglove is not None or args.foxglove_record is not None
    if wants_view and config.plan_candidates == 0:   # the view draws the scored candidates
        config = dataclasses.replace(config, plan_candidates=FAN_CANDIDATES)
    if args.print_config:   # what this run would use, the view's plan_candidates included
        print(to_toml(config), end="")
        return 0
    view = view_from_args(args)
    # checks everything before the view binds its port
    svc = Service(config, tlog_dir=args.tlog_dir, restore_progress=_restore_progress)
    stop, old = _stop_on_signals()
    try:
        if view is not None:
            view.start()
            svc.add_listener(view.publish)
        with svc:
            # the vehicles' camera frames, for the view only (the service's estimator never reads them)
            subs = [] if view is None else subscribe_view(view, svc.session, config.prefix, service=False, truth=False)
            completed = svc.core.mission_reason if svc.core.mission == Mission.COMPLETED else None
            for line in override_warnings(svc.core.overridden, over, _file_keys(args.config), config.journal,
                                          completed=completed):
                print(line, file=sys.stderr, flush=True)
            if svc.core.joined:
                print(f"robustloc serve: warning: the journal {config.journal} holds the mission of vehicles "
                      f"{sorted(set(config.vehicles) - set(svc.core.joined))}; vehicles {svc.core.joined} join it "
                      "(each from its first heartbeat)", file=sys.stderr, flush=True)
            print(start_line(svc.core.config, svc.zenoh_where, None if view is None else view.where), flush=True)
            sdnotify.notify(f"READY=1\nSTATUS=serving vehicles {list(config.vehicles)}")
            watchdog = sdnotify.watchdog_interval()
            next_report = time.monotonic() + WAIT_REPORT
            next_ping = time.monotonic()
            last_health = None
            while not stop.wait(0.2):
                if isinstance(svc.error, RobustlocError):   # a known fail-stop (the journal cannot write)
                    raise RobustlocError(f"service stopped: {svc.error}")
                if svc.error is not None:
                    raise RobustlocError(f"worker died: {svc.error!r}")
                if watchdog is not None and time.monotonic() >= next_ping and svc.worker_alive():
                    next_ping = time.monotonic() + watchdog
                    sdnotify.notify("WATCHDOG=1")   # none while the worker is stuck: systemd restarts us
                if view is not None:   # the live view's log: health changes, as `robustloc view` logs them
                    level, text = health_text(svc.health())
                    if health_gist(text) != last_health:
                        view.log_line(level, text)
                        last_health = health_gist(text)
                if time.monotonic() >= next_report:
                    next_report = time.monotonic() + WAIT_REPORT
                    report = svc.waiting_report()
                    if report:
                        log.warning("%s", report)
                        if view is not None:
                            view.log_line("warning", report)
            sdnotify.notify("STOPPING=1")
            for sub in subs:
                sub.undeclare()
    finally:
        if view is not None:
            view.close()
        restore_signals(old)
    print("robustloc serve: stopped cleanly", flush=True)
    return 0


def _restore_progress(done: int, total: int, within: float) -> None:
    """While start() replays the journal (before READY=1): more start-up time from systemd
    at each report, so a slow restore is never killed for TimeoutStartSec and a stuck one,
    which stops reporting, still is."""
    sdnotify.extend_timeout(RESTORE_EXTEND * within, f"restoring the journal: {done} of {total} events")
    if 0 < done < total:   # a restore that lasts past its first report: the operator sees it go on
        print(f"robustloc serve: restoring the journal: {done} of {total} events", file=sys.stderr, flush=True)


def with_readable_scenario(config: ServiceConfig) -> ServiceConfig:
    """``config``, or, when its scenario cannot be read here but its journal recorded the
    contents its mission resumes with (they win on a restart, docs/configuration.md),
    ``config`` resolved to those, with a warning line; the ConfigError otherwise."""
    try:
        config.mission()
        return config
    except ConfigError as exc:
        if not Path(config.journal).is_file():
            raise
        check_single_writer(config.journal)   # in use: that error, not this one
        with open_existing(config.journal) as journal:
            first = journal.first("config")
        recorded = None if first is None else first.payload.get("estimator")
        if not isinstance(recorded, dict) or not isinstance(recorded.get("mission"), dict):
            raise
        mission = journaled_estimator_config([first], config, where=f"journal {config.journal}").mission()
        print(f"robustloc serve: warning: {exc}: the mission resumes with the contents the journal "
              f"{config.journal} recorded", file=sys.stderr, flush=True)
        return config.with_mission(mission)


def start_line(config: ServiceConfig, zenoh_where: str, foxglove: str | None = None) -> str:
    """The line ``serve`` prints once it runs: the effective values (a resumed journal's)."""
    return (f"robustloc serve: prefix {config.prefix}, vehicles {list(config.vehicles)}, "
            f"criterion {config.criterion}, estimator {config.estimator}, lag {config.lag}, "
            f"scenario {config.scenario}, journal {config.journal}; zenoh {zenoh_where}"
            + ("" if foxglove is None else f"; foxglove {foxglove}"))


def _file_keys(path: str | None) -> set[str]:
    """The [service] keys a --config file sets (it was read and checked already)."""
    if path is None:
        return set()
    with open(path, "rb") as fh:
        return set(tomllib.load(fh).get("service", {}))


def override_warnings(overridden: dict[str, tuple[str, str]], flags: dict[str, Any], file_keys: set[str],
                      journal: str, command: str = "serve", completed: str | None = None) -> list[str]:
    """One warning line for each setting asked for by a flag or the --config file that the
    journal's recorded one overrides (``Recovery.overridden`` for ``serve`` resuming it,
    ``Replayed.overridden`` for ``replay`` and ``export``, which rebuild the live run's graph).
    ``completed``: the reason of the journal's completed mission, which ``serve`` does not
    resume (nothing of it changes): one line says so first."""
    lines = []
    if completed is not None:
        lines.append(f"robustloc {command}: warning: the journal {journal} holds a completed mission ({completed}): "
                     "no vehicle is commanded and its settings stay as recorded; a new --journal starts another "
                     "mission")
    for key, (asked, recorded) in overridden.items():
        if key in flags:
            what = "--no-guard" if key == "guard" else f"--{key.replace('_', '-')} {asked}"
        elif key in file_keys:
            what = f"{key} = {asked} of --config"
        else:
            continue
        if command == "serve" and completed is not None:
            then = f"the completed mission keeps its recorded {key} {recorded} (to use it, start a new --journal)"
        elif command == "serve":
            how = ("robustloc client config set changes it live" if key in RUNTIME_KEYS
                   else "to use it, start a new --journal")
            then = f"the mission resumes with its recorded {key} {recorded} ({how})"
        else:
            then = f"the {command} uses its recorded {key} {recorded} (the graph the live run built)"
        lines.append(f"robustloc {command}: warning: the journal {journal} overrides {what}: {then}")
    return lines


def warn_replayed(replayed: Replayed, config: str | None, journal: str, command: str) -> None:
    """``replay`` and ``export``: on stderr, :func:`override_warnings` of what of the
    --config file the journal overrode (as ``serve`` warns), and one line when the journal's
    mission has a heading bound past MAX_HEADING_BOUND_DEG (its estimates are biased)."""
    lines = override_warnings(replayed.overridden, {}, _file_keys(config), journal, command)
    if replayed.mission.beyond_heading_limit:
        lines.append(f"robustloc {command}: warning: the journal {journal} records "
                     f"{past_heading_limit(replayed.mission)}: its estimates are biased and overconfident "
                     "(docs/estimator.md)")
    for line in lines:
        print(line, file=sys.stderr, flush=True)


def _stop_on_signals() -> tuple[threading.Event, dict]:
    """An event set by SIGTERM or SIGINT, and the handlers it replaced (restore_signals)."""
    stop = threading.Event()
    return stop, stop_on_signals(stop, note=True)


def run_router(args: argparse.Namespace) -> int:
    """A zenoh session in router mode until SIGTERM/SIGINT; every WAIT_REPORT s (at -v)
    how many routers, peers and clients it has."""
    settings = settings_from_args(args)
    if settings.config_file is None:
        settings = dataclasses.replace(settings, mode="router")
    elif json.loads(make_config(settings).get_json("mode")) != "router":
        raise ConfigError(f"{settings.config_file}: mode must be \"router\" for robustloc router")
    with open_session(settings) as session:
        print(f"robustloc router: zenoh {describe(settings)}; zid {session.zid()}", flush=True)
        stop, old = _stop_on_signals()
        try:
            while not stop.wait(WAIT_REPORT):
                log.info("router %s: %d router(s), %d peer(s) linked", session.zid(),
                         len(list(session.info.routers_zid())), len(list(session.info.peers_zid())))
        finally:
            restore_signals(old)
    print("robustloc router: stopped", flush=True)
    return 0


def run_view_command(args: argparse.Namespace) -> int:
    if args.print_layout:
        print(json.dumps(foxglove_layout(), indent=2))
        return 0
    prefix = keys.check_prefix(args.prefix)
    settings = settings_from_args(args)
    view = view_from_args(args, name="robustloc view")
    if view is None:
        raise ConfigError("view needs --foxglove PORT (the WebSocket Foxglove connects to) or --foxglove-record FILE")
    with open_session(settings) as session, view:
        print(f"robustloc view: prefix {prefix}; zenoh {describe(settings)}; foxglove {view.where}", flush=True)
        stop, old = _stop_on_signals()
        try:
            run_view(session, prefix, view, stop)
        finally:
            restore_signals(old)
    print("robustloc view: stopped", flush=True)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    if args.every is not None and args.every < 1:
        raise ConfigError(f"--every must be a positive integer, got {args.every}")
    # the graph the live run built (its estimator, lag, scenario), whatever the defaults now
    replayed = replay_journal(args.journal, args.config, allow_unknown=args.allow_unknown)
    warn_replayed(replayed, args.config, args.journal, "replay")
    events, timed = replayed.events, replayed.timed
    snaps = [snap for _wall, snap in timed]
    if not snaps:
        print(f"{args.journal}: {len(events)} events, no bearing")
        return 0
    # a machine reading --json wants every estimate; a person reading the table, a sample
    every = args.every if args.every is not None else 1 if args.json else 10
    if not args.json:
        print(f"{'update':>6} {'bearings':>8} {'source x':>10} {'source y':>10} {'sigma_max':>10}  state")
    for i, s in enumerate(snaps):
        if i % every and i != len(snaps) - 1:
            continue
        sig = sigma_max(s.known_cov)
        if args.json:
            print(json.dumps({"update": s.step, "bearings": s.bearings, "observable": s.observable,
                              "source": None if s.source is None else [float(c) for c in s.source],
                              "sigma_max": sig, "reason": s.reason}))
        else:
            src = ("-", "-") if s.source is None else (f"{s.source[0]:.5f}", f"{s.source[1]:.5f}")
            print(f"{s.step:>6} {s.bearings:>8} {src[0]:>10} {src[1]:>10} "
                  f"{'-' if sig is None else f'{sig:.5f}':>10}  {'observable' if s.observable else s.reason}")
    return 0
