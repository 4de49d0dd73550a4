"""``robustloc demo``: SITL rover + service (+ vision bridge) on loopback Zenoh.

The composition root's demo: the one place, with the CLI, that wires the service and the
simulator together (the service never imports sim/).

Two real Zenoh sessions over ``tcp/127.0.0.1:<free port>`` (multicast scouting off): the
service's, which listens, and the vehicle side's (SITL rover in lockstep, vision
bridge with ``--camera``), which connects. The service drives the rover through
MAVLink over Zenoh exactly as it would drive ArduPilot; the demo itself only watches
``<prefix>/estimate`` (progress) and ``<prefix>/sim/truth`` (ground truth, for the
plot), which the service never reads.

A fleet scenario (``vehicles = [...]``) runs every one of its vehicles, each a SITL rover
at its own start, all planned by the one service.

Outputs in ``out``: ``trajectory.png``, ``result.json``
(``{"steps", "error", "criterion", "wall_s", ...}``), ``journal.db`` and ``vehicle-<id>.tlog``
for each vehicle (the MAVLink traffic both ways, as MAVProxy logs it: ``mavlogdump.py``,
MAVExplorer).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import signal
import socket
import sys
import threading
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from robustloc.bridges import keys
from robustloc.bridges.messages import Estimate
from robustloc.bridges.vision import VisionBridge
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.errors import ConfigError, RobustlocError
from robustloc.service.cli import add_common
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.foxglove import FAN_CANDIDATES, FoxgloveView, add_foxglove_arguments, covariance_ellipse, view_from_args
from robustloc.service.foxglove import subscribe as subscribe_view
from robustloc.service.journal import check_creatable_dir, make_dir
from robustloc.signals import restore_signals, stop_on_signals
from robustloc.sim.plots import map_axes, save_figure, stamp
from robustloc.sim.report import metre_decimals
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

log = logging.getLogger(__name__)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class DemoOptions:
    out: Path = Path("out/demo")
    camera: bool = False
    steps: int | None = None     # None: the scenario's steps
    seed: int = 1
    scenario: str = "paper-2016"
    criterion: str = "posterior-d"
    candidates: int = 360
    estimator: str = "graph"
    guard: bool = True
    quiet: bool = False
    timeout: float = 600.0
    prefix: str = "robustloc"


@dataclass
class DemoResult:
    completed: bool
    steps: int
    estimate: tuple[float, float] | None
    source: tuple[float, float]
    error: float | None
    sigma_axes: tuple[float, float] | None
    wall_s: float
    criterion: str
    journal: str
    bearings: int
    reason: str = ""
    truth: list = field(default_factory=list)
    observable: bool = False
    estimate_reason: str = ""   # why the source is not observable (the estimator's reason), or ""
    initial_range: float = 0.0  # m, the vehicles' mean start range: the decimals of the table's metres
    vehicle_steps: dict = field(default_factory=dict)   # vehicle id -> its steps (a fleet's: steps is their sum)

    def to_json(self) -> dict[str, Any]:
        return {"steps": self.steps, "error": self.error, "criterion": self.criterion, "wall_s": self.wall_s,
                "completed": self.completed, "estimate": self.estimate, "source": self.source,
                "sigma_axes_1sigma": self.sigma_axes, "bearings": self.bearings, "journal": self.journal,
                "reason": self.reason, "observable": self.observable, "estimate_reason": self.estimate_reason,
                "vehicle_steps": self.vehicle_steps}

    def table(self) -> str:
        nd = metre_decimals(self.initial_range)
        est = "-" if self.estimate is None else f"({self.estimate[0]:.{nd}f}, {self.estimate[1]:.{nd}f}) m"
        if self.estimate is not None and not self.observable:
            est += " (a placeholder: the source is not observable yet)"
        axes = "-" if self.sigma_axes is None else f"{self.sigma_axes[0]:.{nd}f} m x {self.sigma_axes[1]:.{nd}f} m"
        rows = [("estimate", est), ("true source", f"({self.source[0]:.{nd}f}, {self.source[1]:.{nd}f}) m"),
                ("error", "-" if self.error is None else f"{self.error:.{nd}f} m"),
                ("observable", "yes" if self.observable else f"no: {self.estimate_reason or 'no estimate'}"),
                ("covariance ellipse (1 sigma)", axes), ("steps", self._steps_text()),
                ("bearings", str(self.bearings)), ("criterion", self.criterion),
                ("wall time", f"{self.wall_s:.1f} s"),
                ("mission", "completed" if self.completed else f"not completed: {self.reason}"),
                ("journal", self.journal)]
        w = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)

    def _steps_text(self) -> str:
        """The steps row: a fleet's total and what each vehicle took (``--steps`` is per vehicle)."""
        per = list(self.vehicle_steps.values())
        if len(per) < 2:
            return str(self.steps)
        if len(set(per)) == 1:
            return f"{self.steps} ({per[0]} a vehicle x {len(per)} vehicles)"
        return f"{self.steps} (" + ", ".join(f"vehicle {v}: {n}" for v, n in self.vehicle_steps.items()) + ")"


def run_demo_mission(opts: DemoOptions, view: FoxgloveView | None = None) -> DemoResult:
    """Run the mission of ``opts``; ``view``: a started live view, fed with the service's
    outputs, the truth and the camera frames."""
    scenario = load_scenario(opts.scenario)
    if opts.steps is None:
        opts = replace(opts, steps=scenario.steps)
    vehicles = tuple(range(1, scenario.n_vehicles + 1))    # a fleet scenario's every vehicle
    journal = opts.out / "journal.db"
    # validated before anything is written
    config = ServiceConfig(prefix=opts.prefix, vehicles=vehicles, scenario=opts.scenario, criterion=opts.criterion,
                           candidates=opts.candidates, estimator=opts.estimator, guard=opts.guard,
                           max_steps=opts.steps, journal=str(journal),
                           plan_candidates=0 if view is None else FAN_CANDIDATES,
                           # a fleet in lockstep rounds, as the comparison plans it
                           rounds=len(vehicles) > 1)
    scenario.check_mavlink(config.arrival_tolerance)
    make_dir(opts.out, "--out folder")
    for suffix in ("", "-wal", "-shm", ".lock"):
        p = Path(str(journal) + suffix)
        if p.exists():
            p.unlink()
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    truth: list[dict] = []
    last: dict[str, Any] = {}
    progress_lock = threading.Lock()
    bar = None
    if not opts.quiet:
        bar = tqdm(total=opts.steps * len(vehicles), desc="mission steps", unit="step",
                   disable=not sys.stderr.isatty())

    t0 = time.monotonic()
    svc_session = open_session(ZenohSettings(listen=(endpoint,)))
    veh_session = None
    try:
        veh_session = open_session(ZenohSettings(connect=(endpoint,)))

        def on_estimate(sample):
            try:
                e = Estimate.from_bytes(sample.payload.to_bytes())
            except RobustlocError:
                return
            with progress_lock:
                last["estimate"] = e

        def on_truth(sample):
            try:
                truth.append(json.loads(sample.payload.to_bytes()))
            except ValueError:
                pass

        subs = [svc_session.declare_subscriber(keys.estimate(opts.prefix), on_estimate),
                svc_session.declare_subscriber(keys.sim_truth(opts.prefix), on_truth)]
        if view is not None:
            subs += subscribe_view(view, svc_session, opts.prefix, service=False)
        sims = [SitlVehicle(scenario, SitlConfig(vehicle=v, seed=opts.seed, lockstep=True, prefix=opts.prefix,
                                                 camera=opts.camera, goniometer=not opts.camera),
                            session=veh_session) for v in vehicles]
        rover_failed = threading.Event()     # a rover's loop ended: its stop() says why
        for sim in sims:
            sim.add_failure_sink(lambda exc: rover_failed.set())
        bridges = [VisionBridge(veh_session, v, opts.prefix) for v in vehicles] if opts.camera else []
        svc = Service(config, session=svc_session, tlog_dir=opts.out)
        if view is not None:
            svc.add_listener(view.publish)
        with svc:
            with ExitStack() as running:
                for sim in sims:
                    running.enter_context(sim)
                deadline = time.monotonic() + opts.timeout
                done_steps = 0
                timed_out = True
                while time.monotonic() < deadline:
                    finished = svc.wait(timeout=0.1)
                    mission = dict(svc.snapshot().get("mission", {}))
                    steps = sum(mission.get("steps", {}).values()) if mission else 0
                    if bar is not None and steps > done_steps:
                        bar.update(steps - done_steps)
                    done_steps = steps
                    if finished:
                        timed_out = False
                        break
                    if svc.error is not None:
                        raise RobustlocError(f"service worker died: {svc.error}")
                    if rover_failed.is_set():
                        break             # leaving the block stops the rovers, the failed one raising
                state = svc.snapshot()
        for bridge in bridges:
            bridge.close()
        for s in subs:
            s.undeclare()
    finally:
        if bar is not None:
            bar.close()
        if veh_session is not None:
            veh_session.close()
        svc_session.close()
    wall = time.monotonic() - t0
    mission = state.get("mission", {})
    est = state.get("estimate") or {}
    src = tuple(float(c) for c in scenario.source)
    estimate = tuple(est["source"]) if est.get("source") else None
    error = None if estimate is None else float(math.dist(estimate, src))
    axes = None
    if est.get("source_cov"):
        ev = np.linalg.eigvalsh(np.asarray(est["source_cov"]))
        axes = (float(math.sqrt(max(ev[1], 0))), float(math.sqrt(max(ev[0], 0))))
    result = DemoResult(completed=mission.get("state") == "completed", steps=sum(mission.get("steps", {}).values()),
                        estimate=estimate, source=src, error=error, sigma_axes=axes, wall_s=round(wall, 2),
                        criterion=opts.criterion, journal=str(journal), bearings=int(est.get("bearings") or 0),
                        reason=(f"timed out after {opts.timeout:g} s (mission {mission.get('state', '?')}"
                                + (f": {mission['reason']}" if mission.get("reason") else "") + ")"
                                if timed_out else mission.get("reason", "")),
                        truth=truth, observable=bool(est.get("observable")),
                        estimate_reason=str(est.get("reason") or ""),
                        initial_range=scenario.initial_range,
                        vehicle_steps={str(v): int(n) for v, n in sorted(mission.get("steps", {}).items(),
                                                                          key=lambda vn: int(vn[0]))})
    (opts.out / "result.json").write_text(json.dumps(result.to_json(), indent=2) + "\n")
    plot_trajectory(result, est.get("source_cov"), opts.out / "trajectory.png", scenario, demo_command(opts))
    return result


def demo_command(opts: DemoOptions) -> str:
    """The command the figure names: this process's own when it is ``robustloc demo`` (after
    a global ``-v``), else the demo command that runs ``opts`` (each option off its default,
    ``--steps`` the run's); quoted for a shell either way."""
    argv = sys.argv[1:]
    if "demo" in argv and all(a.startswith("-") for a in argv[:argv.index("demo")]):
        return shlex.join(["robustloc", "demo", *argv[argv.index("demo") + 1:]])
    base = DemoOptions()
    flags = [("--scenario", opts.scenario != base.scenario, opts.scenario),
             ("--criterion", opts.criterion != base.criterion, opts.criterion),
             ("--steps", opts.steps is not None, opts.steps), ("--seed", opts.seed != base.seed, opts.seed),
             ("--candidates", opts.candidates != base.candidates, opts.candidates),
             ("--estimator", opts.estimator != base.estimator, opts.estimator),
             ("--timeout", opts.timeout != base.timeout, f"{opts.timeout:g}")]
    words = ["robustloc", "demo", *(w for flag, used, v in flags if used for w in (flag, str(v))),
             *(["--camera"] if opts.camera else []), *([] if opts.guard else ["--no-guard"]), "--out", str(opts.out)]
    return shlex.join(words)


#: the paths' colours: matplotlib's cycle without the estimate's (C2), the source's red (C3)
#: and the odometry belief's grey (C7), so a fleet's third or fourth path is never read as either
PATH_COLOURS = tuple(f"C{i}" for i in (0, 1, 4, 5, 6, 8, 9))
#: past the seventh vehicle the colours come round again, in the next style (not the belief's
#: dashes): up to MAX_VEHICLES (16) paths, no two alike
PATH_STYLES = ("-", "-.", ":")


def plot_trajectory(result: DemoResult, cov, path: Path, scenario, command: str | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=110)
    # world frame: x north, y east; plotted as a map, east to the right, north up (sim.plots.map_axes)
    ids = sorted({int(r.get("vehicle", 1)) for r in result.truth})
    for i, v in enumerate(ids):
        rows = [r for r in result.truth if int(r.get("vehicle", 1)) == v]
        pts = [(r["x"], r["y"]) for r in rows if "x" in r]
        bel = [tuple(r["believed"][:2]) for r in rows if "believed" in r]
        name = "" if len(ids) == 1 else f" {v}"
        if pts:
            a = np.asarray(pts)
            ax.plot(a[:, 1], a[:, 0], PATH_STYLES[i // len(PATH_COLOURS) % len(PATH_STYLES)],
                    color=PATH_COLOURS[i % len(PATH_COLOURS)], lw=1.5, label=f"true path{name}")
        if bel:
            b = np.asarray(bel)
            ax.plot(b[:, 1], b[:, 0], "--", color="C7", lw=1.0, label="odometry belief" if i == 0 else None)
    for n in range(1, scenario.n_vehicles + 1):
        start = scenario.for_vehicle(n).start
        ax.plot(start[1], start[0], "ks", label="start" if n == 1 else None)
    ax.plot(result.source[1], result.source[0], "r*", ms=14, label="true source")
    if result.estimate is not None:
        ax.plot(result.estimate[1], result.estimate[0], "x", color="C2", ms=10, mew=2, label="estimate")
        if cov is not None:
            ell = covariance_ellipse(result.estimate, cov, 3.0, 100)   # (north, east) points
            ax.plot(np.append(ell[:, 1], ell[0, 1]), np.append(ell[:, 0], ell[0, 0]), color="C2", lw=1,
                    label="3-sigma ellipse")
    map_axes(ax)
    ax.set_aspect("equal", adjustable="datalim")
    err = "-" if result.error is None else f"{result.error:.{metre_decimals(result.initial_range)}f} m"
    n, per = scenario.n_vehicles, list(result.vehicle_steps.values())   # a fleet's vehicles may end apart
    steps = (f"{result.steps} steps" if n == 1 else f"{result.steps // n} steps x {n} vehicles" if len(set(per)) < 2
             else f"{result.steps} steps (" + ", ".join(map(str, per)) + ")")
    ax.set_title(f"robustloc demo: {scenario.name}, {result.criterion}, {steps}, error {err}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    stamp(fig, command or "robustloc demo")
    save_figure(fig, path)


def register(sub: Any) -> None:
    d = sub.add_parser("demo")
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument("--camera", action="store_true", help="bearings from the camera through the OpenCV bridge")
    d.add_argument("--steps", type=int, default=None,
                   help="mission steps per vehicle (default the scenario's steps: 120 for the presets)")
    d.add_argument("--seed", type=int, default=1, help="SITL noise seed (default 1)")
    d.add_argument("--scenario", default="paper-2016", help="scenario preset or TOML (default paper-2016)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    add_common(d, max_steps_help="the same as --steps, serve's name for it (at least 1: a demo's mission ends)")
    add_foxglove_arguments(d)
    d.set_defaults(func=run_demo)


@contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt, as Ctrl-C does, so a demo stopped
    by a supervisor (``kill``, ``timeout``, systemd) unwinds the same way: the service
    stops, the sessions close and the Foxglove recording gets its summary and footer. A
    second SIGTERM while it unwinds is ignored. Only the main thread can take signals; elsewhere nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    def once(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)   # a second SIGTERM must not cut the unwinding
        signal.default_int_handler(signum, frame)

    previous = signal.signal(signal.SIGTERM, once)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_demo(args: argparse.Namespace) -> int:
    with sigterm_as_ctrl_c():
        return _run_demo(args)


def _run_demo(args: argparse.Namespace) -> int:
    flag = "--steps" if args.max_steps is None else "--max-steps"     # --max-steps: serve's name for it
    steps = args.steps if args.max_steps is None else args.max_steps
    if steps is None:
        steps = load_scenario(args.scenario).steps
    if steps < 1:
        raise ConfigError(f"{flag} must be a positive integer in a demo (its mission ends; serve's "
                          f"--max-steps 0 runs without a budget), got {steps}")
    if args.seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {args.seed}")
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be a positive number of seconds, got {args.timeout:g}")
    out = check_creatable_dir(args.out, "--out folder")
    opts = DemoOptions(out=out, camera=args.camera, steps=steps, seed=args.seed,
                       scenario=args.scenario, criterion=args.criterion or "posterior-d",
                       candidates=args.candidates or 360, estimator=args.estimator or "graph",
                       guard=True if args.guard is None else args.guard, quiet=args.quiet,
                       timeout=args.timeout)
    view = view_from_args(args, name="robustloc demo")
    if view is None:
        result = run_demo_mission(opts)
        print(result.table())
        return 0 if result.completed else 1
    with view:
        print(f"robustloc demo: live view {view.where} (Foxglove: open connection, Foxglove WebSocket; "
              "layout docs/foxglove-layout.json)", flush=True)
        result = run_demo_mission(opts, view)
        print(result.table())
        if view.port is not None:
            # from the line on: a stop the moment a reader sees it is the awaited one; taken by
            # whichever thread the kernel hands it to (robustloc.signals), as serve's and sim's
            stop = threading.Event()
            previous = stop_on_signals(stop)
            try:
                print(f"robustloc demo: the live view stays on {view.url}; Ctrl-C to stop", flush=True)
                stop.wait()
            finally:
                restore_signals(previous)
                if previous:   # (the main thread's) the demo unwinds now, its recording not yet
                    # finished: a SIGTERM is ignored from here, as after sigterm_as_ctrl_c's first
                    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return 0 if result.completed else 1
