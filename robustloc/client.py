"""``robustloc client``: the service's Zenoh API from a shell (docs/api.md).

    robustloc client --zenoh-connect tcp/127.0.0.1:7447 status
    robustloc client ... estimate              # the latest estimate, JSON
    robustloc client ... watch [--count N] [--wait S]   # estimates and plans as they come, one JSON line each
    robustloc client ... config get | config set criterion=lookahead-d candidates=90
    robustloc client ... mission start | pause | resume [--vehicle N] | stop | status

The same Zenoh flags as every command (``--zenoh-connect``, ``--zenoh-config`` or
``$ZENOH_CONFIG``, ...). A refused request (``{"ok": false}``) and no reply within
``--timeout`` are one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

import zenoh
import zenoh.ext

from robustloc.bridges import keys
from robustloc.bridges.zenoh_session import (
    ZenohSettings,
    add_zenoh_arguments,
    describe,
    open_session,
    settings_from_args,
)
from robustloc.errors import ConfigError, InputError, RobustlocError, TransportError, float_as_written, shown

MISSION_COMMANDS = ("start", "pause", "resume", "stop", "status")
RETRY = 0.05   # s between gets while the session is still meeting the service
WATCH_POLL = 0.1   # s between checks of a watch's silence


def register(sub: Any) -> None:
    p = sub.add_parser("client")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="Zenoh key prefix (default robustloc)")
    p.add_argument("--timeout", type=float, default=10.0, help="s to wait for the service's reply (default 10)")
    add_zenoh_arguments(p)
    what = p.add_subparsers(dest="client_command", metavar="WHAT", required=True)
    what.add_parser("status", help="health and mission state")
    what.add_parser("estimate", help="the latest estimate, JSON")
    w = what.add_parser("watch", help="estimates and plans as they come (the latest first), one JSON line each")
    w.add_argument("--count", type=int, default=0, help="stop after this many samples (default: until Ctrl-C)")
    w.add_argument("--wait", type=float, default=None, metavar="S",
                   help="give up (exit 1) when nothing has come in S s (default: keep waiting, and say so on "
                        "stderr after --timeout s)")
    c = what.add_parser("config", help="read or change the runtime config")
    # metavars name them in argparse's refusals as --help shows them (not by their dests); a
    # default makes the KEY=VALUEs optional there too (set's need of one is run's to say)
    c.add_argument("action", choices=("get", "set"), metavar="{get,set}")
    c.add_argument("changes", nargs="*", default=[], metavar="KEY=VALUE",
                   help="for set: values in JSON (strings may be bare)")
    m = what.add_parser("mission", help="start, pause, resume, stop or status")
    m.add_argument("mission_command", choices=MISSION_COMMANDS,   # not "command": the CLI's own
                   metavar="{" + ",".join(MISSION_COMMANDS) + "}")
    m.add_argument("--vehicle", type=int, help="with resume: hand this vehicle back from its operator")
    p.set_defaults(func=run)


def parse_changes(items: list[str]) -> dict[str, Any]:
    """``["candidates=90", "criterion=lookahead-d"]`` -> ``{"candidates": 90, "criterion": "lookahead-d"}``;
    ConfigError for a key given twice (which value is meant is the user's to say) and for a
    number a float cannot hold (:func:`robustloc.errors.float_as_written`)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"config set takes KEY=VALUE, got {shown(item)}")
        if key in out:   # the service refuses a name given twice; so does its client, before sending
            raise ConfigError(f"config set names {shown(key)} twice: give each key once")
        try:
            out[key] = json.loads(text, parse_float=float_as_written)
        except InputError as exc:   # 1e-400 would be sent as 0 (for step: the scenario's step)
            raise ConfigError(f"config set {key}: {exc}") from exc
        except ValueError:
            out[key] = text
    if not out:
        raise ConfigError("config set needs at least one KEY=VALUE")
    return out


def query(session: zenoh.Session, key: str, payload: dict | None, timeout: float, where: str) -> bytes:
    """The first reply to a get on ``key``; retried until ``timeout`` s while the session
    is still meeting the service; TransportError naming the endpoints if none comes."""
    body = None if payload is None else json.dumps(payload).encode()
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        for reply in session.get(key, payload=body, timeout=max(left, 0.1)):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            if reply.err is not None and _is_refusal(reply.err.payload.to_bytes()):
                return reply.err.payload.to_bytes()   # the service's refusal ({"ok": false, "error": ...})
            # any other error reply (Zenoh's own "Timeout": the queryable did not answer in time)
            # is no answer: retried until the deadline
        if time.monotonic() >= deadline:
            raise TransportError(f"no reply on {key} within {timeout:g} s: is the service running (or has it "
                                 f"published one yet), and does this session reach it? zenoh {where}")
        time.sleep(RETRY)


def _is_refusal(raw: bytes) -> bool:
    """True for the service's error reply, a JSON object with ``"ok": false``."""
    try:
        reply = json.loads(raw)
    except ValueError:
        return False
    return isinstance(reply, dict) and reply.get("ok") is False


def _answer(raw: bytes, what: str) -> dict[str, Any]:
    reply = json.loads(raw)
    if isinstance(reply, dict) and reply.get("ok") is False:
        raise RobustlocError(f"{what} refused: {reply.get('error')}")
    return reply


def _print(obj: Any) -> None:
    print(json.dumps(obj, sort_keys=True), flush=True)


def run(args: argparse.Namespace) -> int:
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    prefix = keys.check_prefix(args.prefix)
    settings: ZenohSettings = settings_from_args(args)
    where = describe(settings)
    with open_session(settings) as session:
        cmd = args.client_command
        if cmd == "status":
            health = json.loads(query(session, keys.service_queryable(prefix, "health"), None, args.timeout, where))
            raw = query(session, keys.service_queryable(prefix, "mission"), {"command": "status"}, args.timeout, where)
            mission = json.loads(raw)
            if isinstance(mission, dict) and mission.get("ok") is False:   # the health says why: print it first
                _print({"health": health, "mission": None})
            mission = _answer(raw, "mission status")
            _print({"health": health, "mission": mission["mission"]})
        elif cmd == "estimate":
            try:
                _print(json.loads(query(session, keys.estimate(prefix), None, args.timeout, where)))
            except TransportError as none:
                # no estimate: is it the service that is missing, or only its first estimate?
                try:
                    health = json.loads(query(session, keys.service_queryable(prefix, "health"), None,
                                              min(args.timeout, 5.0), where))
                except TransportError:
                    raise none from None
                # the service's API module loads the estimator (GTSAM): only here, not at every client's start
                from robustloc.service.api import health_text
                raise TransportError(f"the service is running but has published no estimate on "
                                     f"{keys.estimate(prefix)} yet ({health_text(health)[1]})") from None
        elif cmd == "config":
            payload = parse_changes(args.changes) if args.action == "set" else None
            if args.action == "get" and args.changes:
                raise ConfigError("config get takes no KEY=VALUE")
            reply = _answer(query(session, keys.service_queryable(prefix, "config"), payload, args.timeout, where),
                            "config change")
            _print(reply.get("config", reply))
        elif cmd == "mission":
            payload = {"command": args.mission_command}
            if args.vehicle is not None:
                payload["vehicle"] = args.vehicle
            reply = _answer(query(session, keys.service_queryable(prefix, "mission"), payload, args.timeout, where),
                            f"mission {args.mission_command}")
            _print(reply["mission"])
        elif cmd == "watch":
            if args.count < 0:
                raise ConfigError(f"--count must be a non-negative integer, got {args.count}")
            if args.wait is not None and not args.wait > 0:
                raise ConfigError(f"--wait must be a positive number of seconds, got {args.wait:g}")
            return watch(session, prefix, args.count, quiet_after=args.timeout, give_up=args.wait, where=where)
    return 0


def watch(session: zenoh.Session, prefix: str, count: int = 0, *, quiet_after: float | None = None,
          give_up: float | None = None, where: str = "") -> int:
    """Print estimates and plans as ``{"key", "payload"}`` JSON lines, the cached latest
    first (AdvancedSubscribers with history); stop after ``count`` (0: until Ctrl-C).
    While nothing has come: after ``quiet_after`` s one line on stderr says it is still
    waiting; after ``give_up`` s TransportError (None: never)."""
    lock, done, seen = threading.Lock(), threading.Event(), [0]
    watched = (keys.estimate(prefix), keys.plan(prefix))

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            if done.is_set():
                return
            try:
                payload = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            _print({"key": str(sample.key_expr), "payload": payload})
            seen[0] += 1
            if count and seen[0] >= count:
                done.set()

    subs = [zenoh.ext.declare_advanced_subscriber(
        session, key, on_sample, history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        for key in watched]
    silence = (f"nothing on {' or '.join(watched)}" + " within {:g} s: is the service running, and does this "
               f"session reach it? zenoh {where}")
    started = time.monotonic()
    try:
        while not done.wait(WATCH_POLL):
            waited = time.monotonic() - started
            if seen[0]:
                continue
            if give_up is not None and waited >= give_up:
                raise TransportError(silence.format(give_up))
            if quiet_after is not None and waited >= quiet_after:
                print(f"robustloc client: {silence.format(quiet_after)}; still waiting (Ctrl-C to stop)",
                      file=sys.stderr, flush=True)
                quiet_after = None
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
        sys.stdout.flush()
    return 0
