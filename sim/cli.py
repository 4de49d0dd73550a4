"""``robustloc sim``: run the SITL rover (STYLE §8: thin over :class:`SitlVehicle`)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import threading
from typing import Any

from robustloc.bridges import keys
from robustloc.bridges.signing import SigningConfig
from robustloc.bridges.zenoh_session import add_zenoh_arguments, describe, open_session, settings_from_args
from robustloc.errors import ConfigError, InputError
from robustloc.signals import restore_signals, stop_on_signals
from robustloc.sim.scenarios import PRESETS, RUNNABLE_CASES, load_scenario
from robustloc.sim.sitl import LOCKSTEP_TICK_US, SitlConfig, SitlVehicle

logger = logging.getLogger(__name__)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"parameter {name}: {value!r} is not a finite number")
    return name.strip().upper(), number


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sim",
        description="Software-in-the-loop rover: MAVLink 2 over Zenoh (<prefix>/<vehicle>/mavlink/{in,out}) "
                    "and/or pymavlink UDP/TCP; goniometer bearings on <prefix>/<vehicle>/bearing, "
                    "ground truth on <prefix>/sim/truth.")
    p.add_argument("--scenario", default="paper-2016",
                   help=f"preset ({', '.join(PRESETS)}), a case of the estimator grid ({', '.join(RUNNABLE_CASES)}) "
                        "or a .toml file (default: paper-2016)")
    p.add_argument("--vehicle", type=int, default=1,
                   help="MAVLink system id (default 1); with a fleet's scenario (its vehicles key) also which of "
                        "its starts, the N-th")
    p.add_argument("--udp", action="append", default=[], metavar="DEVICE",
                   help="pymavlink device, e.g. udpout:127.0.0.1:14550, udpin:0.0.0.0:14551, tcpin:0.0.0.0:5760 "
                        "(repeatable)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                       help="simulated time, as fast as possible while driving; deterministic for a seed (default)")
    clock.add_argument("--realtime", dest="lockstep", action="store_false", help="simulated time = wall clock")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: random, printed on the start line)")
    p.add_argument("--camera", action="store_true", help="also publish rendered camera frames on <prefix>/<vehicle>/camera")
    p.add_argument("--no-goniometer", dest="goniometer", action="store_false",
                   help="publish no goniometer bearings: another sensor gives them (robustloc bridge vision with "
                        "--camera, or examples/bearing_publisher.py --from-sim-truth)")
    p.add_argument("--param", action="append", type=_param, default=[], metavar="NAME=VALUE",
                   help="parameter default, e.g. FS_GCS_ENABLE=1 (repeatable)")
    p.add_argument("--prefix", default="robustloc", help="Zenoh key prefix (default robustloc)")
    p.add_argument("--no-zenoh", action="store_true", help="no Zenoh session: MAVLink over --udp only")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key (32 bytes, mode 0600): every link signs and refuses unsigned "
                        "frames (Zenoh and --udp)")
    p.add_argument("--allow-unsigned", action="append", default=[], metavar="MSG",
                   help="message accepted unsigned when signing, e.g. HEARTBEAT (repeatable)")
    p.add_argument("--bearing-key", default="", metavar="FILE",
                   help="HMAC key file of the bearings (as --signing-key; {vehicle} -> the vehicle id), "
                        "for a service started with the same --bearing-key")
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    scenario.check_mavlink()
    if args.no_zenoh and not args.udp:
        raise ConfigError("sim: with --no-zenoh give at least one --udp device")
    if args.seed is not None and args.seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {args.seed}")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be a positive number of seconds, got {args.duration}")
    try:
        keys.check_vehicle_id(args.vehicle, "--vehicle")
    except InputError as exc:
        raise ConfigError(str(exc)) from exc
    if args.camera:   # the camera's frames are OpenCV's (the vision extra); nothing else of sim needs it
        try:
            import robustloc.bridges.frames  # noqa: F401
        except ModuleNotFoundError as exc:
            raise ConfigError(f"sim --camera needs {exc.name}: pip install 'robustloc[vision]'") from exc
    config = SitlConfig(vehicle=args.vehicle, seed=args.seed, lockstep=args.lockstep, tick_us=LOCKSTEP_TICK_US,
                        udp=tuple(args.udp), prefix=args.prefix, camera=args.camera, params=tuple(args.param),
                        bearing_key=args.bearing_key, goniometer=args.goniometer)
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        session, where = None, "no zenoh"
        if not args.no_zenoh:
            settings = settings_from_args(args)
            session = stack.enter_context(open_session(settings))
            where = f"zenoh {describe(settings)}"
        if args.udp:
            where += f"; MAVLink on {', '.join(args.udp)}"
        signing = None
        if args.signing_key:
            signing = SigningConfig(key_file=args.signing_key, allow_unsigned=frozenset(args.allow_unsigned))
        vehicle = SitlVehicle(scenario, config, session=session, signing=signing)
        vehicle.add_failure_sink(lambda exc: stop.set())   # its loop ended: stop() says why, exit 1
        logger.info("sim: vehicle %d, scenario %s, %s, seed %s (noise entropy %s)", args.vehicle, scenario.name,
                    "lockstep" if args.lockstep else "realtime", vehicle.rover.seed, vehicle.rover.seed_sequence.entropy)
        previous = stop_on_signals(stop)
        try:
            with vehicle:
                start = vehicle.rover.scenario.start   # a fleet's scenario: this vehicle's
                system = vehicle.rover.system
                print(f"robustloc sim: vehicle {args.vehicle}"
                      f"{f' (MAVLink system {system})' if system != args.vehicle else ''} ({scenario.name}, "
                      f"start {start[0]:g}, "
                      f"{start[1]:g}) running, seed "
                      f"{vehicle.rover.seed} (--seed reruns it), prefix {args.prefix}; "
                      f"{where}; Ctrl-C to stop", flush=True)
                stop.wait(args.duration)
        finally:
            restore_signals(previous)
    return 0
