"""A camera measuring while its rover drives, behind a radio link that loses telemetry.

    python benchmarks/telemetry_gaps.py [--seconds 300] [--loss 0.05 0.10] [--camera-hz 5 10] [--seed 0]
        [--telemetry-hz 4] [--seeds 1] [--max-acceleration A] [--what-if replace|bound-as-std|true-range]

The service's core runs in this process on a real SQLite journal (a temp folder), fed
through pymavlink's codec in the order the frames would arrive. The rover drives legs of
``--leg`` m (straight, at ``--speed`` m/s, speeding up and braking at ``--accel`` m/s², a
pause of 0.5 s and a new heading of ±90° at each corner); its LOCAL_POSITION_NED comes at
``--telemetry-hz`` (4 Hz: MAVProxy's stream rate; 1 Hz: a stock Rover's ``SRn_POSITION``)
of its own clock with 3 mm of EKF jitter, each sample lost with probability
``--loss`` (independently), arriving 20 ± 10 ms after its time; a camera takes a bearing
of the source (15, 10) m at ``--camera-hz`` (1° of noise, its sigma said), arriving 30 ms
after its time. The mission is idle (nothing commanded: the rover drives on its own).
The service runs with ``--max-acceleration`` (m/s²; the configuration's default if not given).
``--what-if`` runs the intake against a counterfactual, for comparison: ``replace`` the rule
before (a placed bearing's sigma replaced by bound / least range, not combined with its own),
``bound-as-std`` the azimuth's bound asin(bound / least range) taken for a std, in quadrature,
``true-range`` the true range as the least range until the estimate has one (what holding a
bearing until a range exists could give at most: it would be placed no sooner nor better).

Per run (each loss x camera rate): bearings taken, refused for a time in a gap of the
telemetry (``bearing.in_telemetry_gap``), other refusals, seconds health said the gap
refusals (checked once a second), samples lost, the longest run of samples lost in a
row, and the placement error of the accepted bearings: the distance from the pose each
went onto (its journaled belief) to where the rover truly was at its time (m: median,
95th percentile, largest); bearings whose sigma was raised for where they were placed
(``bearing.sigma_for_placement``) and the median raise; when the source first had a range (s
of the rover's clock) and how many bearings were refused until then; the final estimate's error (m) and
NEES (its error over its own covariance, chi^2(2) for a consistent estimate: 2 on average).
With ``--seeds n`` each configuration runs n times (seeds ``--seed`` on) and the line gives
the sums of the counts, the medians of the errors and the mean NEES. Last, one JSON line
with every run.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.messages import Bearing
from robustloc.service import intake
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal

SOURCE = (15.0, 10.0)
JITTER = 0.003              # m, the EKF's noise on each position
CAMERA_SIGMA = math.radians(1.0)
GAP_REASON = "stamped in a gap of its telemetry"


class Sink:
    """The service's outputs, dropped (nothing is commanded: the mission is idle)."""

    def publish(self, topic: str, payload: bytes) -> None:
        pass

    def send(self, vehicle: int, msg) -> None:
        pass

    def commands_sent(self) -> None:
        pass


class Drive:
    """The rover's true path: legs of ``leg`` m from (0, 0), a trapezoidal speed profile
    (``speed`` m/s, ``accel`` m/s²), ``pause`` s stopped at each corner, each leg's heading
    the last one ±90° at most (rng). ``at(t)``: (x, y) m at time ``t`` s (arrays too)."""

    def __init__(self, seconds: float, rng: np.random.Generator, leg: float = 4.0, speed: float = 1.0,
                 accel: float = 1.0, pause: float = 0.5) -> None:
        ramp = min(speed / accel, math.sqrt(leg / accel))        # s speeding up (and braking)
        top = accel * ramp
        drive = 2.0 * ramp + (leg - accel * ramp * ramp) / top   # s a leg takes
        corners, times, arcs = [np.zeros(2)], [0.0], [0.0]
        heading, t = 0.0, 0.0
        while t < seconds + 10.0:
            heading += rng.uniform(-math.pi / 2, math.pi / 2)
            corners.append(corners[-1] + leg * np.array([math.cos(heading), math.sin(heading)]))
            t += pause
            times.append(t)
            arcs.append(arcs[-1])
            # the arc length along the leg at a fine grid of its time
            for tau in np.linspace(0.0, drive, 200)[1:]:
                if tau < ramp:
                    s = 0.5 * accel * tau * tau
                elif tau > drive - ramp:
                    s = leg - 0.5 * accel * (drive - tau) ** 2
                else:
                    s = 0.5 * accel * ramp * ramp + top * (tau - ramp)
                times.append(t + tau)
                arcs.append((len(corners) - 2) * leg + s)
            t += drive
        self.times, self.arcs = np.array(times), np.array(arcs)
        self.corners = np.array(corners)
        self.corner_arcs = leg * np.arange(len(corners))

    def at(self, t):
        s = np.interp(t, self.times, self.arcs)
        return np.interp(s, self.corner_arcs, self.corners[:, 0]), np.interp(s, self.corner_arcs, self.corners[:, 1])


def events(drive: Drive, seconds: float, loss: float, camera_hz: float, rng: np.random.Generator,
           telemetry_hz: float = 4.0) -> tuple[list, dict]:
    """(arrival wall s, kind, ...) in arrival order, and the link's losses."""
    out, lost, run, longest = [], 0, 0, 0
    for k in range(1, int(seconds * telemetry_hz)):
        t = k / telemetry_hz
        if t > 2.0 and rng.random() < loss:    # the first two seconds come whole: the vehicle registers
            lost, run = lost + 1, run + 1
            longest = max(longest, run)
            continue
        run = 0
        x, y = drive.at(t)
        out.append((t + 0.02 + rng.uniform(-0.01, 0.01), "position", t,
                     float(x + rng.normal(0, JITTER)), float(y + rng.normal(0, JITTER))))
    seq, t = 0, 2.0
    while t < seconds - 1.0:
        seq += 1
        x, y = drive.at(t)
        az = math.atan2(SOURCE[1] - y, SOURCE[0] - x) + rng.normal(0, CAMERA_SIGMA)
        out.append((t + 0.03, "bearing", t, az, seq))
        t += 1.0 / camera_hz
    out += [(float(s), "second") for s in range(1, int(seconds) + 1)]
    return sorted(out, key=lambda e: e[0]), {"lost": lost, "longest_loss_run": longest}


def run(seconds: float, loss: float, camera_hz: float, seed: int, folder: Path, telemetry_hz: float = 4.0,
        max_acceleration: float | None = None, **drive_args) -> dict:
    rng = np.random.default_rng(seed)
    drive = Drive(seconds, rng, **drive_args)
    evs, link = events(drive, seconds, loss, camera_hz, rng, telemetry_hz)
    limits = {} if max_acceleration is None else {"max_acceleration": max_acceleration}
    config = ServiceConfig(vehicles=(1,), journal=str(folder / f"j-{loss}-{camera_hz}-{telemetry_hz}-{seed}.db"),
                           autostart=False, step=2.0, sigma_floor=0.0, **limits)
    now = [0.0]
    mav = M.MAVLink(None, srcSystem=1, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)

    def wire(msg):
        return mav.decode(bytearray(msg.pack(mav)))
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Sink(), clock=lambda: now[0])
        core.handle_mavlink(1, wire(mav.heartbeat_encode(10, 3, 0, 15, 4)), 0.0)
        core.handle_mavlink(1, wire(mav.attitude_encode(0, 0, 0, 0.0, 0, 0, 0)), 0.0)
        degraded = bearings = 0
        ranged = None   # (vehicle s, bearings refused until then) when the source first had a range
        for ev in evs:
            now[0] = ev[0]
            if ev[1] == "position":
                core.handle_mavlink(1, wire(mav.local_position_ned_encode(int(round(1000 * ev[2])), ev[3], ev[4],
                                                                          0, 0, 0, 0)), ev[0])
            elif ev[1] == "bearing":
                bearings += 1
                core.handle_bearing_payload(1, Bearing(vehicle=1, time=ev[2], azimuth=ev[3], frame="world",
                                                       sigma=CAMERA_SIGMA, seq=ev[4], sensor="camera").to_bytes(),
                                            ev[0])
            else:
                core.tick(ev[0])
                degraded += any(GAP_REASON in r for r in core.health(True)["reasons"])
            core.flush(ev[0])
            if ranged is None and core.snapshot is not None and core.snapshot.known_cov is not None:
                ranged = (ev[2] if len(ev) > 2 else ev[0], core.counters.get("rejected.bearing", 0))
        core.tick(now[0] + 1.0)
        core.flush(now[0] + 1.0, force=True)
        beliefs = [journal_pose(e) for e in journal.events(("vehicle", "odometry"))]
        errors, raises = [], []
        for e in journal.events(("bearing",)):
            x, y = drive.at(e.payload["time"])
            bx, by = beliefs[e.payload["pose_index"]]
            errors.append(math.hypot(bx - x, by - y))
            if e.payload["sigma"] > e.payload["sigma_reported"]:
                raises.append(e.payload["sigma"] / e.payload["sigma_reported"])
        gap = core.counters.get("bearing.in_telemetry_gap", 0)
        errors = np.array(errors) if errors else np.zeros(1)
        snap = core.snapshot
        cov = None if snap is None or snap.source is None else snap.known_cov
        miss = None if cov is None else np.asarray(snap.source, float) - np.array(SOURCE)
        return {"loss": loss, "camera_hz": camera_hz, "telemetry_hz": telemetry_hz, "seed": seed,
                "max_acceleration": config.max_acceleration, "seconds": seconds, "bearings": bearings,
                "accepted": len(errors), "in_gap_refused": gap,
                "other_refused": core.counters.get("rejected.bearing", 0) - gap,
                "sigma_raised": len(raises),
                "sigma_raise_median": round(float(np.median(raises)), 3) if raises else 1.0,
                "degraded_s": degraded, **link,
                "range_s": None if ranged is None else round(ranged[0], 3),
                "refused_before_range": None if ranged is None else ranged[1],
                "placement_m": {"median": round(float(np.median(errors)), 4),
                                "p95": round(float(np.percentile(errors, 95)), 4),
                                "max": round(float(errors.max()), 4)},
                "source_error_m": None if miss is None else round(float(np.linalg.norm(miss)), 4),
                "nees": None if miss is None else round(float(miss @ np.linalg.solve(cov, miss)), 3)}


def what_if(name: str | None) -> None:
    """Patch the intake in this process for ``--what-if`` (module docstring)."""
    if name == "replace":
        intake.placed_sigma = lambda sigma, bound, least: (math.inf if least is None or least <= 0
                                                           else max(sigma, bound / least))
    elif name == "true-range":
        estimated = intake.BearingIntake._least_range

        def least_range(self, at):
            least = estimated(self, at)
            return math.hypot(SOURCE[0] - at[0], SOURCE[1] - at[1]) if least is None else least
        intake.BearingIntake._least_range = least_range
    elif name == "bound-as-std":
        intake.placed_sigma = lambda sigma, bound, least: (math.inf if least is None or bound >= least
                                                           else math.hypot(sigma, math.asin(bound / least)))


def journal_pose(e) -> tuple[float, float]:
    p = e.payload
    return tuple(p["start"][:2]) if e.kind == "vehicle" else tuple(p["belief"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--loss", type=float, nargs="+", default=[0.05, 0.10])
    ap.add_argument("--camera-hz", type=float, nargs="+", default=[5.0, 10.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--leg", type=float, default=4.0)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--accel", type=float, default=1.0)
    ap.add_argument("--telemetry-hz", type=float, nargs="+", default=[4.0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--max-acceleration", type=float, default=None)
    ap.add_argument("--what-if", choices=("replace", "bound-as-std", "true-range"), default=None)
    args = ap.parse_args()
    what_if(args.what_if)
    runs = []
    with tempfile.TemporaryDirectory() as folder:
        for telemetry_hz in args.telemetry_hz:
            for loss in args.loss:
                for hz in args.camera_hz:
                    rs = [run(args.seconds, loss, hz, seed, Path(folder), telemetry_hz=telemetry_hz,
                              max_acceleration=args.max_acceleration, leg=args.leg, speed=args.speed,
                              accel=args.accel) for seed in range(args.seed, args.seed + args.seeds)]
                    runs += rs
                    print(summary(rs), flush=True)
    print(json.dumps({"runs": runs}))


def summary(rs: list[dict]) -> str:
    """One line of the runs of one configuration (several seeds: sums, medians, mean NEES)."""
    r = rs[0]

    def total(key):
        return sum(x[key] for x in rs)

    def median(get):
        values = [get(x) for x in rs if get(x) is not None]
        return round(float(np.median(values)), 4) if values else None
    nees = [x["nees"] for x in rs if x["nees"] is not None]
    return (f"telemetry {r['telemetry_hz']:g} Hz, loss {r['loss']:.0%}, camera {r['camera_hz']:g} Hz, "
            f"max_acceleration {r['max_acceleration']:g}, {len(rs)} run(s): {total('in_gap_refused')} of "
            f"{total('bearings')} bearings refused in a gap ({total('other_refused')} otherwise), "
            f"{total('sigma_raised')} with their sigma raised (median x{median(lambda x: x['sigma_raise_median'])}), "
            f"health degraded {total('degraded_s')} s of {total('seconds'):g}; {total('lost')} samples lost, at most "
            f"{max(x['longest_loss_run'] for x in rs)} in a row; a range of the source at median "
            f"{median(lambda x: x['range_s'])} s, {sum(x['refused_before_range'] or 0 for x in rs)} refused before it; "
            f"placement error median "
            f"{median(lambda x: x['placement_m']['median'])} m, 95 % {median(lambda x: x['placement_m']['p95'])} m, "
            f"max {max(x['placement_m']['max'] for x in rs)} m; final error median "
            f"{median(lambda x: x['source_error_m'])} m, mean NEES "
            f"{round(float(np.mean(nees)), 2) if nees else None} ({len(nees)} estimated)")


if __name__ == "__main__":
    main()
