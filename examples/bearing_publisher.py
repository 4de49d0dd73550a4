"""A minimal bearing sensor for robustloc: Unix-stamped bearings on ``<prefix>/<vehicle>/bearing``.

    python examples/bearing_publisher.py --connect tcp/192.168.1.10:7447 --vehicle 1 [--frame body]
    python examples/bearing_publisher.py --connect tcp/127.0.0.1:7447 --connect tcp/127.0.0.1:7448 --from-sim-truth
        # against robustloc sim --no-goniometer --zenoh-listen tcp/127.0.0.1:7448 --zenoh-connect tcp/127.0.0.1:7447

The session is robustloc's own (:func:`robustloc.bridges.zenoh_session.open_session`): peer
mode, multicast scouting off, no listener, connected to each ``--connect`` and nothing else.
Bearings go out on robustloc's bearing publisher
(:func:`robustloc.bridges.zenoh_session.declare_bearing_publisher`), which keeps the last of
them for a service that was down when they were taken; a sensor of your own uses it too.
Zenoh peers do not route for each other, so a stand-in below that reads another process's
samples connects to that process too (it listens: ``--zenoh-listen``), not only to the service.

A real sensor replaces :func:`read_sensor` (one azimuth, rad, from +x = north toward +y =
east in ``world`` frame, or from the vehicle's heading in ``body`` frame). Each bearing is
stamped with the sensor computer's Unix time (``"clock": "unix"``); the service ties it to
the vehicle's boot clock through the vehicle's SYSTEM_TIME, so this computer's clock must be
synchronised with the autopilot's GPS time (NTP or PPS), to a few ms. Start it after the
service: the publisher's cache hands a service started later the bearings taken before it
heard the vehicle too, and those are refused, counted (nothing places them).

Two stand-ins for a sensor, for trying the chain end to end:

- ``--from-sim-truth`` against ``robustloc sim --no-goniometer`` on Zenoh (the flag keeps the
  SITL's own goniometer quiet, so this is the only sensor): on each pose the simulator reports
  on ``<prefix>/sim/truth`` (armed, arrival) it measures the true bearing with Gaussian noise
  of ``--sigma`` and publishes it at once (the rover stands still there); ``--connect`` the
  service and the simulator;
- ``--beacon X,Y``: a beacon at a surveyed point (m, LOCAL_NED): each time the vehicle comes
  to rest (its LOCAL_POSITION_NED on ``<prefix>/<vehicle>/mavlink/out``, as the UDP bridge
  or the SITL put it there) it publishes the bearing of the beacon from that position, with
  noise; it works against ArduPilot SITL or hardware through ``robustloc bridge udp``;
  ``--connect`` the service and the bridge (docs/ardupilot.md).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import threading
import time

import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing
from robustloc.bridges.zenoh_session import ZenohSettings, declare_bearing_publisher, open_session
from robustloc.errors import RobustlocError
from robustloc.signals import restore_signals, stop_on_signals


def read_sensor() -> float:
    """One azimuth from the real sensor, rad. Replace this."""
    raise NotImplementedError("plug your sensor in here, or run with --from-sim-truth")


def session(*connect: str) -> zenoh.Session:
    """A session connected to the ``connect`` locators only: it listens nowhere."""
    return open_session(ZenohSettings(connect=connect))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True, action="append",
                    help="Zenoh endpoint of the service, e.g. tcp/127.0.0.1:7447; repeat it for the process a "
                         "stand-in reads (the bridge for --beacon, the simulator for --from-sim-truth)")
    ap.add_argument("--prefix", default="robustloc")
    ap.add_argument("--vehicle", type=int, default=1)
    ap.add_argument("--frame", choices=("world", "body"), default="world")
    ap.add_argument("--sigma", type=float, default=math.radians(3.0), help="bearing std, rad (default 3 deg)")
    ap.add_argument("--rate", type=float, default=1.0, help="Hz, real-sensor mode")
    ap.add_argument("--from-sim-truth", action="store_true", help="measure robustloc sim's truth (a stand-in)")
    ap.add_argument("--beacon", help="X,Y: a beacon at a surveyed point, m LOCAL_NED (a stand-in)")
    ap.add_argument("--count", type=int, default=0, help="stop after this many bearings (0 = never)")
    args = ap.parse_args(argv)
    if args.beacon and args.frame != "world":
        ap.error("--beacon gives world-frame bearings (drop --frame body)")
    # Ctrl-C or SIGTERM sets ``done`` from whichever thread the kernel hands it to (Zenoh's
    # own threads among them): a main thread asleep in done.wait() would never see it else
    done = threading.Event()
    previous = stop_on_signals(done)
    try:
        return publish_until(args, done)
    finally:
        restore_signals(previous)


def publish_until(args: argparse.Namespace, done: threading.Event) -> int:
    """Publish bearings as ``args`` say until ``done`` is set (or ``--count`` reached)."""
    try:
        s = session(*args.connect)
    except RobustlocError as exc:   # a bad locator, a port Zenoh cannot reach: one line
        print(f"bearing_publisher: error: {exc}", file=sys.stderr)
        return 1
    # robustloc's bearing publisher: it keeps its last bearings, so a service that was down
    # (restarted mid-step) or cut off gets back those taken meanwhile, and counts any it missed
    pub = declare_bearing_publisher(s, keys.bearing(args.prefix, args.vehicle))
    sent = [0]
    rng = random.Random()

    def publish(azimuth: float) -> None:
        b = Bearing(vehicle=args.vehicle, time=time.time(), azimuth=azimuth, frame=args.frame, sigma=args.sigma,
                    sensor="example", seq=sent[0], clock="unix")
        pub.put(b.to_bytes())
        sent[0] += 1
        if args.count and sent[0] >= args.count:
            done.set()

    def on_truth(sample: zenoh.Sample) -> None:
        ev = json.loads(sample.payload.to_bytes())
        if ev.get("vehicle") != args.vehicle or ev.get("event") not in ("armed", "arrival"):
            return
        sx, sy = ev["source"]
        m = math.atan2(sy - ev["y"], sx - ev["x"])
        if args.frame == "body":
            m -= ev["heading"]
        publish(math.remainder(m + rng.gauss(0.0, args.sigma), 2 * math.pi))

    parser = mavlink2.MAVLink(None)
    looked: dict[str, tuple[float, float] | None] = {"at": None, "last": None}

    def on_mavlink(sample: zenoh.Sample) -> None:
        try:
            msgs = parser.parse_buffer(sample.payload.to_bytes()) or []
        except mavlink2.MAVError:
            return
        for msg in msgs:
            if msg.get_type() != "LOCAL_POSITION_NED" or msg.get_srcSystem() != args.vehicle:
                continue
            here = (msg.x, msg.y)
            # at rest (two samples at one place, no velocity) somewhere new: look once
            if here == looked["last"] and math.hypot(msg.vx, msg.vy) < 1e-6 and here != looked["at"]:
                bx, by = (float(v) for v in args.beacon.split(","))
                publish(math.remainder(math.atan2(by - msg.y, bx - msg.x) + rng.gauss(0.0, args.sigma), 2 * math.pi))
                looked["at"] = here
            looked["last"] = here

    try:
        if args.beacon:
            sub = s.declare_subscriber(keys.mavlink_out(args.prefix, args.vehicle), on_mavlink)
            done.wait()
            sub.undeclare()
        elif args.from_sim_truth:
            sub = s.declare_subscriber(keys.sim_truth(args.prefix), on_truth)
            done.wait()
            sub.undeclare()
        else:
            while not done.is_set():
                publish(read_sensor())
                done.wait(1.0 / args.rate)
    finally:
        s.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
