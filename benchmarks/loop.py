"""Closed-loop latency: bearing published -> next SET_POSITION_TARGET_LOCAL_NED on mavlink/in.

    python benchmarks/loop.py [--steps 1000] [--rate 20] [--warmup 120] [--lag N] [--no-hog]

The service runs as its own process (``robustloc serve``, listening on a free loopback
port); a minimal MAVLink vehicle in this process (connected over ``tcp/127.0.0.1``)
answers every target at once: LOCAL_POSITION_NED at the target, then a bearing
(paper-2016 noise). The clock starts when the bearing is put and stops when the next
target frame arrives on the vehicle's ``mavlink/in`` key (the raw Zenoh sample; it is
decoded after the time is taken). ``--warmup`` steps first grow the graph (the issue's
"120-step graph"), then ``--steps`` are timed at ``--rate`` Hz. Half a period after each
timed step, a raw Zenoh ping/pong between this process and an echo process, at the same
payload size, gives the transport's own two-process round trip *at the same moment*
(the VM's speed drifts within a run, so the ping is interleaved with the loop, not run
after it). The service's own timings per step are read from what it publishes on
``<prefix>/estimate`` (paired with the step by its update count): estimator update,
planning, the journal's durable write (on its own thread, overlapping the update),
bearing delivered -> worker, bearing delivered -> target handed to Zenoh.

Prints a table and, last, one JSON line
``{"loop_p50_ms", "loop_p99_ms", "ping_p50_ms", "overhead_p50_ms", "plan_p50_ms", ...}``.
The overhead of a step is loop - ping - (update + plan) of that step: everything the
service adds beyond the transport and its computation (hand-offs, decoding, the part of
the journal write not hidden behind the computation, packing and publishing);
``overhead_p50_ms`` is its median over the timed steps, and ``overhead_of_p50s_ms`` the
difference of the three medians (the figure earlier versions of this script printed,
with the ping run after the loop). Then (unless ``--no-hog``) the same run again beside
one CPU-hog process (a pure-Python busy loop, one of the machine's CPUs' worth):
``overhead_p50_ms_loaded`` and ``ping_p50_ms_loaded``, with the ratios of both runs'
overhead to their ping (``overhead_vs_ping``, ``overhead_vs_ping_loaded``).

``--target-cold N`` only times the target's message and frame, the service's way
(:func:`~robustloc.bridges.autopilot.position_target` and the link's packer) against
pymavlink's, each the first call after 45 ms asleep (:func:`target_cold`).

``--floor`` adds a run of the same loop against the service's *skeleton* (:func:`skeleton`,
its own process, started as ``loop.py --skeleton ENDPOINT JOURNAL``): the service's
structure without its logic. Its Zenoh session, bearing subscriber and MAVLink link are
made as the service makes them; the callback hands the bearing to a worker thread; the
worker decodes it (``Bearing.from_bytes``), sends two rows to the service's
:class:`~robustloc.service.journal.Journal` (its writer process, kept off the worker's
CPU), runs ``--floor-compute`` ms of Python in place of the update and the plan, waits
until the rows are durable and sends the target through the link (the service's
packer), then yields as the service does. Its overhead (``floor_overhead_p50_ms``,
``floor_vs_ping``) is what this design costs beyond the ping on this machine at this
moment with no service logic at all; ``--floor-no-journal`` also runs it without the
journal (``floor_no_journal_overhead_p50_ms``): what the durable write before the target
costs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink, new_mavlink
from robustloc.bridges.messages import Bearing, Estimate
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.graphs.models import azimuth, wrap_angle

SOURCE = np.array([0.0, 1.0])
BOUND = math.radians(10.0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeVehicle:
    """Heartbeat (GUIDED, armed), and an instant arrival + bearing for every target."""

    def __init__(self, session, prefix: str = "robustloc") -> None:
        self.link = MavlinkLink(session, 1, side="vehicle", prefix=prefix, source_system=1, source_component=1)
        self.targets: queue.Queue = queue.Queue()
        # the clock stops when the frame arrives on mavlink/in (raw sample), then it is decoded
        self.parser = new_mavlink(255, 0)
        self.raw_sub = session.declare_subscriber(keys.mavlink_in(prefix, 1), self._on_frame)
        self.bearing_pub = session.declare_publisher(keys.bearing(prefix, 1))
        self.t_ms = 0
        self.rng = np.random.default_rng(7)
        self._stop = threading.Event()
        self._hb = threading.Thread(target=self._heartbeats, daemon=True)
        self._hb.start()

    def _on_frame(self, sample) -> None:
        t = time.perf_counter()
        for msg in self.parser.parse_buffer(sample.payload.to_bytes()) or []:
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.targets.put((t, float(msg.x), float(msg.y)))

    def _heartbeats(self) -> None:
        while not self._stop.is_set():
            self.link.send(self.link.mav.heartbeat_encode(10, 3, 1 | 128, 15, 4))  # rover, ardupilot, GUIDED, armed
            self._stop.wait(0.5)

    def position(self, x: float, y: float) -> None:
        self.link.send(self.link.mav.local_position_ned_encode(self.t_ms, x, y, 0, 0, 0, 0))
        if self.t_ms == 0:   # its heading, as an autopilot streams it: the start pose waits for it
            self.link.send(self.link.mav.attitude_encode(self.t_ms, 0, 0, 0.0, 0, 0, 0))

    def bearing(self, x: float, y: float) -> float:
        m = wrap_angle(azimuth(SOURCE, [x, y]) + self.rng.uniform(-BOUND, BOUND))
        b = Bearing(vehicle=1, time=self.t_ms / 1000.0, azimuth=m, frame="world", sigma=BOUND / math.sqrt(3))
        payload = b.to_bytes()
        t0 = time.perf_counter()
        self.bearing_pub.put(payload)
        return t0

    def close(self) -> None:
        self._stop.set()
        self._hb.join(2)
        self.bearing_pub.undeclare()
        self.raw_sub.undeclare()
        self.link.close()


class Pinger:
    """Round trips b -> echo process -> b of ``size``-byte payloads, one at a time."""

    def __init__(self, b, size: int) -> None:
        self._got: queue.Queue = queue.Queue()
        self._sub = b.declare_subscriber("bench/pong", lambda s: self._got.put(time.perf_counter()))
        self._pub = b.declare_publisher("bench/ping")
        self._payload = bytes(size)

    def once(self, timeout: float = 2.0) -> float:
        """One round trip (ms), or NaN if the pong did not come within ``timeout`` s."""
        while not self._got.empty():   # a late pong of an earlier ping
            self._got.get_nowait()
        t0 = time.perf_counter()
        self._pub.put(self._payload)
        try:
            return 1e3 * (self._got.get(timeout=timeout) - t0)
        except queue.Empty:
            return math.nan

    def close(self) -> None:
        for x in (self._sub, self._pub):
            x.undeclare()


ECHO = """
import sys, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", '["%s"]' % sys.argv[1])
with zenoh.open(conf) as s:
    pub = s.declare_publisher("bench/pong")
    sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
    print("ready", flush=True)
    sys.stdin.read()
"""


def skeleton(endpoint: str, journal_path: str, compute_ms: float, prefix: str = "robustloc",
             durable: bool = True) -> None:
    """The service's structure without its logic (see the module docstring), until stdin
    closes; ``durable=False``: without the journal (nothing is written before the target)."""
    import zenoh.ext

    from robustloc.bridges import autopilot
    from robustloc.service.daemon import SWITCH_INTERVAL
    from robustloc.service.journal import Journal

    sys.setswitchinterval(SWITCH_INTERVAL)
    session = open_session(ZenohSettings(listen=(endpoint,)))
    journal = Journal(journal_path) if durable else None
    link = MavlinkLink(session, 1, side="gcs", prefix=prefix, source_system=255, source_component=190,
                       recv_queue=False, inbox_size=0)
    inbox: queue.Queue = queue.Queue(maxsize=4096)
    est_pub = session.declare_publisher(keys.estimate(prefix))
    count = [0]
    first = threading.Event()

    def on_mavlink(msg) -> None:   # the first position gets the first target, as a running mission's
        if msg.get_type() == "LOCAL_POSITION_NED" and not first.is_set():
            inbox.put(("position",))

    link.add_callback(on_mavlink)
    sub = zenoh.ext.declare_advanced_subscriber(
        session, f"{prefix}/*/bearing", lambda smp: inbox.put(("bearing", smp.payload.to_bytes(), time.perf_counter())),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
        recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
    state = session.declare_queryable(
        keys.service_queryable(prefix, "state"),
        lambda q: q.reply(keys.service_queryable(prefix, "state"), json.dumps({"estimate": {"bearings": count[0]}})))
    mav = new_mavlink(255, 190)

    def target(x: float, y: float, stamp: int) -> None:
        link.send(autopilot.encode(mav, 1, autopilot.GoTo(x, y, stamp)))
        os.sched_yield()

    def work() -> None:
        x = y = 0.0
        while True:
            item = inbox.get()
            if item is None:
                return
            if item[0] == "position":
                first.set()
                target(x, y, 0)
                continue
            received = item[2]
            t0 = time.perf_counter()
            b = Bearing.from_bytes(item[1])
            count[0] += 1
            written = None if journal is None else journal.append_many_async(
                [("bearing", 1, {"azimuth": b.azimuth, "time": b.time}), ("update", None, {"bearings": 1})])
            t1 = time.perf_counter()
            while time.perf_counter() < t1 + compute_ms / 1e3:   # in place of the update and the plan
                pass
            t2 = time.perf_counter()
            if written is not None:
                written.result()
            t3 = time.perf_counter()
            y += 0.01
            target(x, y, int(1000 * b.time))
            t4 = time.perf_counter()
            ms = lambda a, b: 1e3 * (b - a)  # noqa: E731
            est_pub.put(Estimate(step=count[0], time=time.time(), source=None, source_cov=None, poses={},
                                 observable=False, reason="skeleton",
                                 timings={"update_ms": ms(t1, t2), "plan_ms": 0.0, "ingest_ms": ms(received, t0),
                                          **({} if journal is None else {"journal_ms": journal.last_write_ms}),
                                          "compute_ms": ms(t1, t2),
                                          "flush_ms": ms(t0, t3), "service_ms": ms(received, t4)}).to_bytes())

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    print("robustloc serve (skeleton)", flush=True)
    sys.stdin.read()
    inbox.put(None)
    worker.join(5)
    for entity in (sub, state, est_pub):
        entity.undeclare()
    link.close()
    if journal is not None:
        journal.close()
    session.close()


def target_cold(rounds: int, pause: float = 0.045) -> dict:
    """The target's message and frame as the service makes them (autopilot.position_target,
    the link's FramePacker) and as pymavlink does (``set_position_target_local_ned_encode``
    and ``msg.pack``), each the first call after ``pause`` s asleep like a 20 Hz step,
    alternating round by round; medians in us, and whether the frames were the same."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    from robustloc.bridges import autopilot
    from robustloc.bridges.framing import frame_packers

    packer = frame_packers(dialect, ("SET_POSITION_TARGET_LOCAL_NED",))[autopilot._TARGET]
    ours, theirs = new_mavlink(255, 190), new_mavlink(255, 190)
    times: dict[str, list[float]] = {"service": [], "pymavlink": []}
    same = True
    for k in range(2 * rounds):
        x, y, stamp = 0.01 * k, 1.0 - 0.01 * k, 100 * k
        time.sleep(pause)
        t0 = time.perf_counter()
        if k % 2:
            frame = bytes(theirs.set_position_target_local_ned_encode(
                stamp, 1, 1, 1, 3580, x, y, 0.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(theirs))
            times["pymavlink"].append(time.perf_counter() - t0)
            same = same and frame == packer.pack_message(autopilot.position_target(1, x, y, stamp), ours)
        else:
            packer.pack_message(autopilot.position_target(1, x, y, stamp), ours)
            times["service"].append(time.perf_counter() - t0)
    return {f"target_{k}_cold_us": round(1e6 * float(np.median(v)), 1) for k, v in times.items()} | {
        "target_frames_same": same}


def run(steps: int, rate: float, warmup: int, lag: int | None = None, floor_ms: float | None = None,
        durable: bool = True) -> dict:
    """Service (or, with ``floor_ms``, its skeleton computing that long; ``durable``: with
    its journal) and echo peer in their own processes; the vehicle side here."""
    svc_ep, echo_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="robustloc-loop-"))
    if floor_ms is None:
        cmd = [sys.executable, "-m", "robustloc.cli", "serve", "--journal", str(tmp / "journal.db"), "--max-steps", "0",
               "--criterion", "posterior-d", "--zenoh-listen", svc_ep] + ([] if lag is None else ["--lag", str(lag)])
    else:
        cmd = [sys.executable, __file__, "--skeleton", svc_ep, str(tmp / "journal.db"), "--floor-compute", str(floor_ms)]
        cmd += [] if durable else ["--skeleton-no-journal"]
    service = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    echo = subprocess.Popen([sys.executable, "-c", ECHO, echo_ep], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    lat, ping = [], []
    timings: dict[int, dict] = {}   # estimator update count -> the service's timings of that step

    def on_estimate(smp) -> None:
        e = Estimate.from_bytes(smp.payload.to_bytes())
        timings[e.step] = dict(e.timings)

    try:
        if "robustloc serve" not in service.stdout.readline() or echo.stdout.readline().strip() != "ready":
            raise RuntimeError("service or echo peer did not start")
        b = open_session(ZenohSettings(connect=(svc_ep, echo_ep)))
        est_sub = b.declare_subscriber(keys.estimate("robustloc"), on_estimate)
        payload_size = len(Bearing(vehicle=1, time=1.0, azimuth=0.1, frame="world", sigma=0.1).to_bytes())
        pinger = Pinger(b, payload_size)
        vehicle = FakeVehicle(b)
        try:
            vehicle.position(0.0, 0.0)
            _t_first, x, y = vehicle.targets.get(timeout=30)
            for k in range(warmup + steps):
                t_start = time.perf_counter()
                vehicle.t_ms += 100
                vehicle.position(x, y)
                t0 = vehicle.bearing(x, y)
                t1, x, y = vehicle.targets.get(timeout=10)
                if k >= warmup:
                    lat.append(1e3 * (t1 - t0))
                    time.sleep(max(0.0, t_start + 0.5 / rate - time.perf_counter()))
                    ping.append(pinger.once())
                time.sleep(max(0.0, t_start + 1.0 / rate - time.perf_counter()))
            time.sleep(0.2)
            state = json.loads(list(b.get(keys.service_queryable("robustloc", "state"), timeout=5))[0]
                               .ok.payload.to_bytes())
            bearings = state["estimate"]["bearings"]
        finally:
            vehicle.close()
            pinger.close()
            est_sub.undeclare()
            b.close()
    finally:
        service.send_signal(signal.SIGTERM)
        service.stdin.close()
        echo.stdin.close()
        for proc in (service, echo):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    # timed step k is the service's update warmup + k + 1 (one update per bearing; checked)
    tail = [timings.get(warmup + k + 1, {}) for k in range(steps)]
    paired = sum(1 for t in tail if t)
    upd = np.array([t.get("update_ms", math.nan) for t in tail])
    plan = np.array([t.get("plan_ms", math.nan) for t in tail])
    extra = {k: np.array([t.get(k, math.nan) for t in tail]) for k in ("ingest_ms", "journal_ms", "compute_ms", "flush_ms", "service_ms")}
    if paired < 0.95 * steps:
        raise RuntimeError(f"only {paired} of {steps} timed steps have the service's timings")
    lat, ping = np.array(lat), np.array(ping)
    p = lambda v, q: float(np.nanpercentile(v, q))  # noqa: E731
    return {"lat": lat, "ping": ping, "comp": upd + plan, "plan": plan, "upd": upd, **extra, "bearings": bearings,
            "overhead": lat - ping - (upd + plan), "paired": paired, "p": p}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--warmup", type=int, default=120)
    ap.add_argument("--lag", type=int, default=None, help="the service's fixed-lag window (default: its own)")
    ap.add_argument("--no-hog", action="store_true", help="skip the second run beside a CPU hog")
    ap.add_argument("--floor", action="store_true", help="then run the loop against the service's skeleton")
    ap.add_argument("--floor-compute", type=float, default=None, metavar="MS",
                    help="the skeleton's Python in place of update + plan (default: the service run's p50)")
    ap.add_argument("--floor-no-journal", action="store_true",
                    help="with --floor: also run the skeleton without its journal (the cost of durability)")
    ap.add_argument("--skeleton", nargs=2, metavar=("ENDPOINT", "JOURNAL"), help=argparse.SUPPRESS)
    ap.add_argument("--skeleton-no-journal", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--target-cold", type=int, default=0, metavar="N",
                    help="only time the target's message + frame, the service's way against pymavlink's, "
                         "each after 45 ms asleep, N rounds")
    args = ap.parse_args()
    if args.skeleton:
        skeleton(*args.skeleton, compute_ms=args.floor_compute, durable=not args.skeleton_no_journal)
        return
    if args.target_cold:
        print(json.dumps(target_cold(args.target_cold) | {"load_avg": [round(x, 2) for x in os.getloadavg()]}))
        return
    r = run(args.steps, args.rate, args.warmup, args.lag)
    loaded = None
    if not args.no_hog:
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            loaded = run(args.steps, args.rate, args.warmup, args.lag)
        finally:
            hog.kill()
            hog.wait()
    p = r["p"]
    floor = bare = None
    if args.floor:
        floor_ms = args.floor_compute if args.floor_compute is not None else p(r["comp"], 50)
        floor = run(args.steps, args.rate, args.warmup, floor_ms=floor_ms)
        if args.floor_no_journal:
            bare = run(args.steps, args.rate, args.warmup, floor_ms=floor_ms, durable=False)
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.steps} steps at "
          f"{args.rate:g} Hz after {args.warmup} warm-up steps, a ping half a period after each; "
          f"graph ended with {r['bearings']} bearings; {r['paired']} steps paired with the service's timings")
    print(f"{'':<28}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for name, v in (("loop (bearing -> target)", r["lat"]), ("zenoh ping/pong", r["ping"]),
                    ("service: estimator update", r["upd"]), ("service: planning", r["plan"]),
                    ("service: update + plan", r["comp"]),
                    ("service: journal write *", r["journal_ms"]),
                    ("service: compute (+ books)", r["compute_ms"]),
                    ("service: step (both done)", r["flush_ms"]),
                    ("service: input -> worker", r["ingest_ms"]),
                    ("service: input -> target", r["service_ms"]),
                    ("overhead (loop-ping-comp) **", r["overhead"])):
        print(f"{name:<28}{p(v, 50):>9.3f}{p(v, 99):>9.3f}{np.nanmax(v):>9.3f}")
    print("* in the journal's writer process, overlapping the computation")
    print("** per step: loop - its ping - (its update + plan)")
    n = len(r["lat"])
    by_graph = {}
    if n > 200:
        print(f"{'graph size (steps)':<28}{'loop p50':>9}{'update':>9}{'plan':>9}")
        for a in range(0, n, 200):
            b = min(a + 200, n)
            name = f"{args.warmup + a}-{args.warmup + b}"
            by_graph[name] = round(p(r["lat"][a:b], 50), 3)
            print(f"{name:<28}{p(r['lat'][a:b], 50):>9.3f}{p(r['upd'][a:b], 50):>9.3f}{p(r['plan'][a:b], 50):>9.3f}")
    # where the overhead goes (medians per step; they add up to the overhead only roughly)
    parts = {"transport beyond the ping": r["lat"] - r["ping"] - r["service_ms"],
             "input -> worker": r["ingest_ms"],
             "staging + journal tail": r["flush_ms"] - r["compute_ms"],
             "bookkeeping in the computation": r["compute_ms"] - r["comp"],
             "target packed + handed to Zenoh": r["service_ms"] - r["ingest_ms"] - r["flush_ms"]}
    print(f"{'overhead, by part':<34}{'p50 ms':>9}")
    for name, v in parts.items():
        print(f"  {name:<32}{p(v, 50):>9.3f}")
    overhead = p(r["overhead"], 50)
    of_p50s = p(r["lat"], 50) - p(r["ping"], 50) - p(r["comp"], 50)
    print(f"overhead beyond ping + update + plan at p50: {overhead:.3f} ms "
          f"(difference of the medians: {of_p50s:.3f} ms)")
    hogged = {}
    if loaded is not None:
        lo_over, lo_ping = p(loaded["overhead"], 50), p(loaded["ping"], 50)
        print(f"beside one CPU hog: loop p50 {p(loaded['lat'], 50):.3f} ms, ping p50 {lo_ping:.3f} ms, "
              f"update + plan p50 {p(loaded['comp'], 50):.3f} ms, overhead p50 {lo_over:.3f} ms "
              f"(x{lo_over / lo_ping:.2f} the ping; quiet run x{overhead / p(r['ping'], 50):.2f})")
        hogged = {"overhead_p50_ms_loaded": round(lo_over, 3), "ping_p50_ms_loaded": round(lo_ping, 3),
                  "loop_p50_ms_loaded": round(p(loaded["lat"], 50), 3),
                  "overhead_vs_ping_loaded": round(lo_over / lo_ping, 3),
                  "overhead_parts_p50_ms_loaded": {
                      "input -> worker": round(p(loaded["ingest_ms"], 50), 3),
                      "target packed + handed to Zenoh": round(p(loaded["service_ms"] - loaded["ingest_ms"]
                                                                   - loaded["flush_ms"], 50), 3)}}
    floored = {}
    if floor is not None:
        fl_over, fl_ping = p(floor["overhead"], 50), p(floor["ping"], 50)
        print(f"the service's skeleton ({p(floor['comp'], 50):.3f} ms of Python in place of update + plan): "
              f"loop p50 {p(floor['lat'], 50):.3f} ms, ping p50 {fl_ping:.3f} ms, overhead p50 {fl_over:.3f} ms "
              f"(x{fl_over / fl_ping:.2f} the ping); input -> worker {p(floor['ingest_ms'], 50):.3f}, "
              f"journal tail {p(floor['flush_ms'] - floor['compute_ms'], 50):.3f}, target "
              f"{p(floor['service_ms'] - floor['ingest_ms'] - floor['flush_ms'], 50):.3f} ms")
        floored = {"floor_overhead_p50_ms": round(fl_over, 3), "floor_ping_p50_ms": round(fl_ping, 3),
                   "floor_vs_ping": round(fl_over / fl_ping, 3), "floor_compute_ms": round(p(floor["comp"], 50), 3),
                   "floor_parts_p50_ms": {
                       "transport beyond the ping": round(p(floor["lat"] - floor["ping"] - floor["service_ms"], 50), 3),
                       "input -> worker": round(p(floor["ingest_ms"], 50), 3),
                       "journal tail": round(p(floor["flush_ms"] - floor["compute_ms"], 50), 3),
                       "target packed + handed to Zenoh": round(p(floor["service_ms"] - floor["ingest_ms"]
                                                                  - floor["flush_ms"], 50), 3)}}
    if bare is not None:
        bare_over, bare_ping = p(bare["overhead"], 50), p(bare["ping"], 50)
        print(f"the skeleton without its journal: overhead p50 {bare_over:.3f} ms, ping p50 {bare_ping:.3f} ms "
              f"(x{bare_over / bare_ping:.2f})")
        floored |= {"floor_no_journal_overhead_p50_ms": round(bare_over, 3),
                    "floor_no_journal_ping_p50_ms": round(bare_ping, 3),
                    "floor_no_journal_vs_ping": round(bare_over / bare_ping, 3)}
    print(json.dumps({"loop_p50_ms": round(p(r["lat"], 50), 3), "loop_p99_ms": round(p(r["lat"], 99), 3),
                      "loop_max_ms": round(float(r["lat"].max()), 3), "ping_p50_ms": round(p(r["ping"], 50), 3),
                      "overhead_p50_ms": round(overhead, 3), "overhead_of_p50s_ms": round(of_p50s, 3),
                      "plan_p50_ms": round(p(r["plan"], 50), 3),
                      "update_p50_ms": round(p(r["upd"], 50), 3), "journal_p50_ms": round(p(r["journal_ms"], 50), 3),
                      "service_p50_ms": round(p(r["service_ms"], 50), 3), "ingest_p50_ms": round(p(r["ingest_ms"], 50), 3),
                      "flush_minus_compute_p50_ms": round(p(r["flush_ms"] - r["compute_ms"], 50), 3),
                      "overhead_parts_p50_ms": {k: round(p(v, 50), 3) for k, v in parts.items()},
                      "loop_p50_by_graph_ms": by_graph, "overhead_vs_ping": round(overhead / p(r["ping"], 50), 3),
                      **hogged, **floored, "load_avg": [round(x, 2) for x in os.getloadavg()],
                      "steps": args.steps, "rate_hz": args.rate}))


if __name__ == "__main__":
    main()
