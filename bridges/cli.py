"""``robustloc bridge udp`` and ``robustloc bridge vision`` (thin over the bridge classes).

Both say on stderr what they bridge and where their Zenoh session listens and connects
(nothing outside the process reaches one without endpoints: the line says so), run until
SIGINT/SIGTERM (or ``--duration`` seconds), then print one JSON line with the bridge's
counters on stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from robustloc.bridges import keys
from robustloc.bridges.router import ENDPOINT_ROLES, UdpRouter
from robustloc.bridges.signing import PayloadKeys
from robustloc.bridges.zenoh_session import add_zenoh_arguments, describe, open_session, settings_from_args
from robustloc.errors import ConfigError, InputError
from robustloc.signals import restore_signals, stop_on_signals

if TYPE_CHECKING:
    from robustloc.bridges.vision import VisionBridge

logger = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    """Add ``bridge {udp,vision}`` to the robustloc command."""
    bridge = subparsers.add_parser("bridge", description="Wire-format bridges between Zenoh and the outside world.")
    sub = bridge.add_subparsers(dest="bridge_command", metavar="BRIDGE", required=True)

    udp = sub.add_parser("udp", help="mirror a vehicle's Zenoh MAVLink keys to a UDP/TCP endpoint",
                         description="Forward raw MAVLink frames between <prefix>/<vehicle>/mavlink/{out,in} and a "
                                     "pymavlink endpoint (udpout:/udpin:/tcp:/tcpin:HOST:PORT).")
    _common(udp)
    udp.add_argument("--endpoint", required=True, metavar="URL",
                     help="pymavlink connection string, e.g. udpout:127.0.0.1:14550")
    udp.add_argument("--endpoint-role", choices=ENDPOINT_ROLES, default="gcs",
                     help="what sits at the endpoint: a ground station (default) or a vehicle such as ArduPilot SITL")
    udp.add_argument("--dialect", default="ardupilotmega", help="pymavlink dialect for CRC checks")
    udp.set_defaults(func=run_udp)

    vis = sub.add_parser("vision", help="camera frames -> bearings with OpenCV",
                         description="Subscribe <prefix>/<vehicle>/camera, publish bearings on "
                                     "<prefix>/<vehicle>/bearing.")
    _common(vis)
    vis.add_argument("--threshold", type=int, default=128, help="grey level threshold (default 128)")
    vis.add_argument("--min-area", type=int, default=4, help="smallest blob, px (default 4)")
    vis.add_argument("--sigma-px", type=float, default=0.5, help="centroid noise, px (default 0.5)")
    vis.add_argument("--max-area-fraction", type=float, default=None,
                     help="largest blob, a fraction of the image; a larger one (a saturated frame, glare) gives "
                          "no bearing (default 0.01)")
    vis.add_argument("--to-world", action="store_true",
                     help="rotate body-frame bearings to the world frame with the frame's heading")
    vis.add_argument("--bearing-key", dest="bearing_key", metavar="FILE",
                     help="sign each bearing with an HMAC by this key file, as the service's --bearing-key "
                          "({vehicle} in the path: one key per vehicle)")
    vis.set_defaults(func=run_vision)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle", type=int, required=True,
                        help=f"MAVLink system id of the vehicle (1..{keys.MAX_VEHICLE_ID})")
    parser.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="Zenoh key prefix (default robustloc)")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run until signal)")
    add_zenoh_arguments(parser)


def _wait_for_stop(duration: float, stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    previous = stop_on_signals(stop)
    try:
        stop.wait(duration if duration > 0 else None)
    finally:
        restore_signals(previous)


def run_udp(args: argparse.Namespace, stop: threading.Event | None = None,
            on_ready: Callable[[UdpRouter], None] | None = None) -> int:
    """Run the router until a signal, ``stop`` or ``--duration``; print its counters."""
    keys.check_vehicle_id(args.vehicle, "--vehicle")
    if args.duration < 0:
        raise InputError("--duration must be >= 0 s")
    settings = settings_from_args(args)
    with open_session(settings) as session, \
            UdpRouter(session, args.vehicle, args.endpoint, prefix=args.prefix, endpoint_role=args.endpoint_role,
                      dialect=args.dialect) as router:
        _started(f"bridge udp: vehicle {args.vehicle} ({keys.mavlink_out(args.prefix, args.vehicle)}, "
                 f"{keys.mavlink_in(args.prefix, args.vehicle)}) <-> {args.endpoint} "
                 f"({'a vehicle' if args.endpoint_role == 'vehicle' else 'a ground station'} there)", describe(settings))
        if on_ready is not None:
            on_ready(router)
        _wait_for_stop(args.duration, stop)
        stats = router.stats
    print(json.dumps({"bridge": "udp", "vehicle": args.vehicle, "endpoint": args.endpoint, **stats}))
    return 0


def run_vision(args: argparse.Namespace, stop: threading.Event | None = None,
               on_ready: Callable[[VisionBridge], None] | None = None) -> int:
    """Run the vision bridge until a signal, ``stop`` or ``--duration``; print its counters."""
    try:
        from robustloc.bridges.vision import VisionBridge, VisionSettings
    except ModuleNotFoundError as exc:
        raise ConfigError(f"bridge vision needs {exc.name}: pip install 'robustloc[vision]'") from exc

    keys.check_vehicle_id(args.vehicle, "--vehicle")
    if args.duration < 0:
        raise InputError("--duration must be >= 0 s")
    largest = {} if args.max_area_fraction is None else {"max_area_fraction": args.max_area_fraction}
    settings = VisionSettings(threshold=args.threshold, min_area=args.min_area, sigma_px=args.sigma_px,
                              to_world=args.to_world, **largest)
    signer = PayloadKeys(args.bearing_key, (args.vehicle,)) if getattr(args, "bearing_key", None) else None
    zenoh_settings = settings_from_args(args)
    with open_session(zenoh_settings) as session, \
            VisionBridge(session, args.vehicle, args.prefix, settings, bearing_keys=signer) as bridge:
        _started(f"bridge vision: vehicle {args.vehicle}, {keys.camera(args.prefix, args.vehicle)} -> "
                 f"{keys.bearing(args.prefix, args.vehicle)}", describe(zenoh_settings))
        if on_ready is not None:
            on_ready(bridge)
        _wait_for_stop(args.duration, stop)
        counters = bridge.counters
    print(json.dumps({"bridge": "vision", "vehicle": args.vehicle, **counters}))
    return 0


def _started(what: str, where: str) -> None:
    """The bridge's start line, on stderr (stdout is its counters' JSON line at the end)."""
    print(f"robustloc {what}; zenoh {where}; Ctrl-C to stop", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Dispatch for callers that expect one ``run``."""
    return int(args.func(args))
