"""One service step in process, without Zenoh: back to back and after an idle pause.

    python benchmarks/step.py [--warmup 120] [--steps 200] [--pause 0.045] [--criterion posterior-d]

A :class:`~robustloc.service.core.ServiceCore` on a real SQLite journal drives one rover
(paper-2016 source at (0, 1), +-10 deg bearings): heartbeat, LOCAL_POSITION_NED at the
target, a bearing there, then the core updates, plans and "sends" the next target (the
outputs only record it). After ``--warmup`` steps, rounds of two timed steps follow:
one right after the previous, one after ``--pause`` s of sleep (the service's 20 Hz).
Prints the service's own timings (update, planning, computation, the step until its
journal write is durable) for both, and, last, one JSON line. For a profile of the
step at 20 Hz: ``py-spy record -f raw -o step.txt -- python benchmarks/step.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges.messages import Bearing
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal

BOUND = math.radians(10.0)
KEYS = ("update_ms", "plan_ms", "compute_ms", "flush_ms")


class Recorder:
    def __init__(self) -> None:
        self.target = None

    def publish(self, topic: str, payload: bytes) -> None:
        pass

    def send(self, vehicle: int, msg) -> None:
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            self.target = (float(msg.x), float(msg.y))

    def commands_sent(self) -> None:
        pass


class Rover:
    def __init__(self, journal: Journal, criterion: str, lag: int = 10, vehicles: tuple[int, ...] = (1,)) -> None:
        """Vehicle 1 is driven; the others of ``vehicles`` are configured and stay silent."""
        self.out = Recorder()
        self.now = 100.0
        config = ServiceConfig(vehicles=vehicles, journal=str(journal.path), criterion=criterion, max_steps=0, lag=lag)
        self.core = ServiceCore(config, journal, self.out, clock=lambda: self.now)
        self.mav = mavlink2.MAVLink(None, 1, 1)
        self.rng = np.random.default_rng(1)
        self.t_ms, self.x, self.y = 0, 0.0, 0.0

    def _msg(self, m) -> None:
        frame = bytes(m.pack(self.mav))
        self.core.handle_mavlink(1, mavlink2.MAVLink(None, 1, 1).parse_buffer(frame)[0], self.now)

    def step(self) -> dict[str, float]:
        self.now += 0.05
        self.t_ms += 100
        self._msg(self.mav.heartbeat_encode(10, 3, 1 | 128, 15, 4))
        self._msg(self.mav.local_position_ned_encode(self.t_ms, self.x, self.y, 0, 0, 0, 0))
        self.core.tick(self.now)
        az = math.atan2(1.0 - self.y, -self.x) + self.rng.uniform(-BOUND, BOUND)
        b = Bearing(vehicle=1, time=self.t_ms / 1000.0, azimuth=az, frame="world", sigma=BOUND / math.sqrt(3))
        self.core.handle_bearing_payload(1, b.to_bytes(), self.now)
        self.core.tick(self.now)
        if self.out.target is not None:
            self.x, self.y = self.out.target
        return {k: self.core.timings.get(k, math.nan) for k in KEYS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warmup", type=int, default=120)
    ap.add_argument("--steps", type=int, default=200, help="timed rounds (one step back to back, one after the pause)")
    ap.add_argument("--pause", type=float, default=0.045)
    ap.add_argument("--criterion", default="posterior-d")
    ap.add_argument("--lag", type=int, default=ServiceConfig().lag, help="the estimator's fixed-lag window")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="robustloc-step-") as tmp:
        with Journal(Path(tmp) / "journal.db") as journal:
            rover = Rover(journal, args.criterion, args.lag)
            for _ in range(args.warmup):
                rover.step()
            hot, idle = [], []
            for _ in range(args.steps):
                hot.append(rover.step())
                time.sleep(args.pause)
                idle.append(rover.step())
            planned = rover.core.counters.get("command.target", 0)
    med = {name: {k: float(np.median([r[k] for r in rows])) for k in KEYS} for name, rows in
           (("back_to_back", hot), ("after_pause", idle))}
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.criterion}; "
          f"{args.warmup} warm-up steps, {args.steps} rounds; {planned} targets sent")
    print(f"{'p50 ms':<16}" + "".join(f"{k:>12}" for k in KEYS))
    for name in med:
        print(f"{name:<16}" + "".join(f"{med[name][k]:>12.3f}" for k in KEYS))
    ratio = med["after_pause"]["compute_ms"] / med["back_to_back"]["compute_ms"]
    print(f"computation after {args.pause:g} s idle: x{ratio:.2f} back to back")
    print(json.dumps({"back_to_back_ms": {k: round(v, 3) for k, v in med["back_to_back"].items()},
                      "after_pause_ms": {k: round(v, 3) for k, v in med["after_pause"].items()},
                      "compute_after_pause_vs_back_to_back": round(ratio, 3), "pause_s": args.pause,
                      "criterion": args.criterion, "targets": planned}))


if __name__ == "__main__":
    main()
