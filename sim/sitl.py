"""The SITL runner: a :class:`~robustloc.sim.protocol.Rover` in a thread with its transports.

:class:`SitlVehicle` is a context manager a test or ``robustloc sim`` starts and stops.
With a Zenoh session it carries MAVLink over Zenoh and publishes bearings
(``<prefix>/<vehicle>/bearing``, cached for late subscribers), camera frames
(``<prefix>/<vehicle>/camera``), the truth (``<prefix>/sim/truth``) and a liveliness
token; mavutil devices (``SitlConfig.udp``) add unsigned UDP/TCP links. Each transport is
a link of its own, as each serial port or UDP output is an ArduPilot channel: what the rover
answers on the asking channel (:meth:`robustloc.sim.protocol.Rover.handle`) goes back on the
transport the request came on.

Clocks: simulated time in integer microseconds. Lockstep: time advances in fixed ticks
(``tick_us``), as fast as the loop allows, only while the rover has a leg to drive;
idle, it stands still while heartbeats, telemetry and the GCS failsafe keep running on
the wall clock. A leg's noise is drawn when its target is accepted, so for a seed and a
sequence of targets each sent after the previous one was reached, the truth trajectory
is identical byte for byte. Realtime: simulated time = wall time since start.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from robustloc.bridges import keys
from robustloc.bridges.signing import PayloadKeys
from robustloc.bridges.zenoh_session import declare_bearing_publisher
from robustloc.errors import ConfigError, InputError, TransportError
from robustloc.sim.protocol import Rover, RoverState
from robustloc.sim.scenarios import Scenario
from robustloc.sim.sensors import BearingReading
from robustloc.sim.transports import MavutilTransport, Transport, ZenohTransport

logger = logging.getLogger(__name__)

LOCKSTEP_TICK_US = 20_000  # 50 Hz physics, like a Rover main loop tick


@dataclass(frozen=True)
class SitlConfig:
    """How to run the SITL: clock, identity and outputs."""

    vehicle: int = 1
    seed: int | None = None
    lockstep: bool = True
    tick_us: int = LOCKSTEP_TICK_US
    udp: tuple[str, ...] = ()
    prefix: str = "robustloc"
    camera: bool = False
    goniometer: bool = True     # publish goniometer bearings (off: the camera + vision bridge give them)
    bearing_key: str = ""       # HMAC key file of the bearings (bridges.signing.PayloadKeys); "" = unsigned
    params: tuple[tuple[str, float], ...] = field(default_factory=tuple)


class SitlVehicle:
    """A :class:`Rover` running in a thread with its transports; a context manager.

    ``session``: an open zenoh.Session (optional): MAVLink over Zenoh, bearings on
    ``<prefix>/<vehicle>/bearing``, camera frames on ``<prefix>/<vehicle>/camera``,
    truth on ``<prefix>/sim/truth``; ``signing``: a
    :class:`robustloc.bridges.signing.SigningConfig` for every MAVLink link, Zenoh and UDP (the
    link then drops unsigned or badly signed frames). ``config.udp``: mavutil device
    strings.
    Extra in-process sinks (tests) can be added before :meth:`start`.
    """

    def __init__(self, scenario: Scenario, config: SitlConfig = SitlConfig(), *, session: Any = None,
                 transports: Iterable[Transport] = (), signing: Any = None) -> None:
        if config.tick_us <= 0 or config.tick_us % 1000:
            raise ConfigError(f"tick_us must be a positive whole number of ms, got {config.tick_us}")
        self.scenario = scenario
        self.config = config
        self.session = session
        self.signing = signing
        self.bearing_keys = PayloadKeys(config.bearing_key, (config.vehicle,)) if config.bearing_key else None
        self.rover = Rover(scenario, vehicle=config.vehicle, seed=config.seed, params=dict(config.params),
                           camera=True if config.camera else None)
        self._inbox: queue.Queue = queue.Queue()
        self._extra_transports = list(transports)
        self._owned: list[Any] = []  # closed on stop
        self._publishers: list[Any] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._failure_sinks: list[Callable[[BaseException], None]] = []

    # sinks for in-process users (call before start)
    def add_truth_sink(self, sink: Callable[[bytes], None]) -> None:
        self.rover.truth_sinks.append(sink)

    def add_bearing_sink(self, sink: Callable[[BearingReading], None]) -> None:
        self.rover.bearing_sinks.append(sink)

    def add_failure_sink(self, sink: Callable[[BaseException], None]) -> None:
        """Called (from the rover's thread) with the error that ended its loop; :meth:`stop`
        then raises it as a TransportError. A caller waiting on the mission wakes on it."""
        self._failure_sinks.append(sink)

    def add_camera_sink(self, sink: Callable[[BearingReading, bytes], None]) -> None:
        """Frames (needs ``config.camera``): the reading the picture shows and the encoded bytes."""
        self.rover.camera_sinks.append(sink)

    def deliver(self, msgs: list[Any], link: int | None = None) -> None:
        """Queue messages received together (a datagram's) for the rover (any thread), handled
        in one pass with no output of the rover's loop between them; ``link``: the index in
        ``rover.transports`` of the link they came on (answers go back there, as ArduPilot
        answers on the asking channel), None: not known (answers on every link)."""
        self._inbox.put((msgs, link))

    def state(self) -> RoverState:
        with self._lock:
            return self.rover.state()

    @property
    def link_stats(self) -> dict[str, int]:
        """Counters of the Zenoh MAVLink link (received, bad_signature, unsigned_rejected, ...);
        empty before :meth:`start` or without a Zenoh session."""
        for t in self._owned:
            if isinstance(t, ZenohTransport):
                return t.link.stats
        return {}

    def start(self) -> "SitlVehicle":
        if self._thread is not None:
            raise InputError("SitlVehicle already started")
        try:
            self._open()
        except BaseException:
            self._close_owned()
            raise
        self._thread = threading.Thread(target=self._run, name=f"sim-rover-{self.config.vehicle}", daemon=True)
        self._thread.start()
        return self

    def _open(self) -> None:
        rover, cfg = self.rover, self.config
        for device in cfg.udp:
            t = MavutilTransport(device, rover.system, self._deliver_from(len(rover.transports)), signing=self.signing,
                                 component=rover.component)
            self._owned.append(t)
            rover.transports.append(t)
        rover.transports.extend(self._extra_transports)
        if self.session is not None:
            z = ZenohTransport(self.session, cfg.vehicle, self._deliver_from(len(rover.transports)),
                               system=rover.system, prefix=cfg.prefix, signing=self.signing,
                               component=rover.component)
            self._owned.append(z)
            rover.transports.append(z)
            # cached, so a service that was down (or cut off) when a bearing was taken gets it
            # back from history on (re)connection: no measurement is lost to a restart
            bearing_pub = declare_bearing_publisher(self.session, keys.bearing(cfg.prefix, cfg.vehicle))
            # truth is for evaluation: never dropped behind a large camera frame (BLOCK)
            truth_pub = self.session.declare_publisher(keys.sim_truth(cfg.prefix),
                                                       congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers += [bearing_pub, truth_pub]
            # liveliness token: <prefix>/liveliness/vehicle/<id> is alive while the SITL runs
            self._publishers.append(self.session.liveliness().declare_token(
                keys.liveliness_vehicle(cfg.prefix, cfg.vehicle)))
            if cfg.goniometer:
                rover.bearing_sinks.append(lambda r: self._put_bearing(bearing_pub, r.to_message().to_bytes()))
            rover.truth_sinks.append(truth_pub.put)
            if cfg.camera:
                camera_pub = self.session.declare_publisher(keys.camera(cfg.prefix, cfg.vehicle))
                self._publishers.append(camera_pub)
                rover.camera_sinks.append(lambda r, payload: camera_pub.put(payload))

    def _deliver_from(self, link: int) -> Callable[[Any], None]:
        """The inbox of the transport that will be ``rover.transports[link]`` (the loop, which
        reads it, starts once every transport is in place)."""
        return lambda msgs: self.deliver(msgs, link)

    def _put_bearing(self, publisher: Any, payload: bytes) -> None:
        if self.bearing_keys is None:
            publisher.put(payload)
        else:
            publisher.put(payload, attachment=self.bearing_keys.sign(self.config.vehicle, payload))

    def _run(self) -> None:
        rover, cfg = self.rover, self.config
        t0 = time.monotonic()
        try:
            with self._lock:
                rover.start(t0)
            while not self._stop.is_set():
                wall = time.monotonic()
                with self._lock:
                    self._drain(wall)
                    if cfg.lockstep:
                        if rover.busy:
                            rover.advance(cfg.tick_us, wall)
                    else:
                        now_us = int((wall - t0) * 1000) * 1000
                        if now_us > rover.time_us:
                            rover.advance(now_us - rover.time_us, wall)
                    rover.service(wall)
                    busy = rover.busy
                    deadline = rover.next_wall_deadline(wall)
                if cfg.lockstep and busy:
                    time.sleep(0)  # as fast as the loop allows, but let the transport threads run
                    continue
                timeout = max(0.0, deadline - time.monotonic())
                if not cfg.lockstep:
                    timeout = min(timeout, cfg.tick_us / 1e6)
                try:
                    msgs, link = self._inbox.get(timeout=timeout)
                except queue.Empty:
                    continue
                with self._lock:
                    wall = time.monotonic()
                    for msg in msgs:
                        rover.handle(msg, wall, self._link(link))
        except Exception as exc:  # surfaced by stop(); the thread must not die silently
            logger.exception("SITL rover loop failed")
            self._error = exc
            for sink in self._failure_sinks:
                sink(exc)

    def _drain(self, wall: float) -> None:
        while True:
            try:
                msgs, link = self._inbox.get_nowait()
            except queue.Empty:
                return
            for msg in msgs:
                self.rover.handle(msg, wall, self._link(link))

    def _link(self, index: int | None) -> Transport | None:
        transports = self.rover.transports
        return transports[index] if index is not None and 0 <= index < len(transports) else None

    def _close_owned(self) -> None:
        for obj in self._owned + self._publishers:
            try:
                obj.close() if hasattr(obj, "close") else obj.undeclare()
            except Exception as exc:  # closing is best effort, every handle gets its turn
                logger.debug("closing %r: %s", obj, exc)
        self._owned.clear()
        self._publishers.clear()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._close_owned()
        if self._error is not None:
            err, self._error = self._error, None
            raise TransportError(f"vehicle {self.config.vehicle}: SITL rover loop failed: {err}") from err

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the loop ends (stop() from another thread); True if it ended."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def __enter__(self) -> "SitlVehicle":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
