"""The long-running daemon: Zenoh pub/sub and queryables around :class:`ServiceCore`.

Threads (STYLE §1: the only module with sessions, threads and an event loop):

- Zenoh's callbacks never wait and never decode: each holds Zenoh's receiving task, and
  every sample behind it on its link, until it returns (past the lease the link closes).
  A MAVLink sample's bytes and arrival go to its link's inbox (bounded in bytes:
  INBOX_BYTES) and are decoded on the link's thread, which hands the messages on to the
  worker's queue (and waits there when it is full: push-back); bearings go through a Zenoh
  channel to a pump thread; queries are answered at once or handed to the worker without
  waiting, in a lane of their own, stamped with their arrival: taken in order with the
  inputs queued before them (a pause or stop at the worker's next step, ahead of them), a
  start or resume then taken after every frame of its vehicles that arrived before it (and
  before any that arrived after), a pause or stop at once;
- one worker owns the core (graph, planner, journal) and drains the queue;
- a heartbeat thread sends our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at 1 Hz to every
  vehicle, only while the worker is alive (it refreshes a watchdog every loop).

Queryables under ``<prefix>/service/``: ``state``, ``health`` and ``config`` reads are
answered from the callback with a snapshot the worker refreshes (no GTSAM, no lock held
for longer than a copy), so they are answered while the worker is behind; ``config`` and
``mission`` with a payload are handed to the worker and answered by it (at once with an
error if its queue is full); a payload under a wildcard
key expression is refused by every queryable it reaches (a write needs the exact key).
Every reply carries its queryable's own key, so ``get <prefix>/**`` returns each under
its name. ``estimate``, ``plan`` and ``diagnostics`` are advanced publishers with a
cache (a late AdvancedSubscriber gets the latest at once) and queryables (a plain get
returns the latest; a get with a payload is refused: they are reads). A liveliness
token ``<prefix>/liveliness/service`` announces the service.

``Service`` wires the sessions and threads to parts that each hold the state only they
use: the worker's (service/worker.py: ``Inputs``, ``Requests``, ``CommandOrder``,
``Watchdog``), what reads are answered from (service/snapshots.py), the queryables' refusals
before their handlers (service/queryables.py) and what health watches besides
(service/watches.py: ``OtherServices``, ``LinkTrouble``).

``Service`` is a context manager; ``stop()`` (also on SIGTERM / Ctrl-C in ``serve``)
finishes the current update, flushes the journal and closes the session.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext

from robustloc.bridges import autopilot, keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.signing import PayloadKeys, SigningConfig, load_key
from robustloc.bridges.tlog import CLOSE_TIMEOUT, TlogWriter
from robustloc.bridges.zenoh_session import ZenohSettings, describe, make_config, open_session
from robustloc.errors import ConfigError, InputError, RobustlocError, StorageError, shown
from robustloc.service.api import health_now, unread_refusal
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.heap import pin_mmap_threshold
from robustloc.service.intake import MAX_PAYLOAD
from robustloc.service.journal import (
    Journal,
    JournalError,
    check_creatable_dir,
    check_journal_path,
    check_single_writer,
    make_dir,
)
from robustloc.service.recovery import ProgressHook
from robustloc.service.vehicles import Link
from robustloc.service.queryables import JSON, Queryables, refuse, reply_json
from robustloc.service.snapshots import LatestSamples, Snapshots
from robustloc.service.watches import LinkTrouble, OtherServices
from robustloc.service.worker import WAKE, WATCHDOG, CommandOrder, Inputs, Requests, Watchdog

log = logging.getLogger(__name__)

WORKER_TICK = 0.05       # s between periodic checks
#: inputs waiting for the worker, and their bytes (each input's payloads plus worker.INPUT_OVERHEAD):
#: the queue is full at either bound, and beyond it Zenoh pushes back. Deep enough that a
#: camera replaying its buffer (tens of thousands of bearings) waits here, where the vehicle's
#: heartbeat goes on being heard, rather than upstream, where a sender's blocked put ends in
#: Zenoh closing its link; bounded in bytes whatever the inputs' size (64 KiB payloads too)
MAX_QUEUE = 65536
MAX_QUEUE_BYTES = 32 << 20
#: inputs the worker takes off the queue before the periodic work, so a backlog goes into
#: one estimator update (whose cost is mostly per update, not per bearing)
DRAIN_BATCH = 4096
#: bearings (each at most MAX_PAYLOAD bytes) the pump's channel holds (see Service._on_bearing_sample)
BEARING_CHANNEL = 4096
BEARINGS_END_POLL = 0.5   # s: how often the pump looks for its subscriber's end while its channel is empty
#: bearing publishers (Zenoh source ids) whose vehicle the sample-miss listener can name: the
#: latest heard; a miss of one forgotten is counted without its vehicle ("a sensor")
BEARING_SOURCES = 4096
SNAPSHOT_AGE = 0.1       # s the state/health snapshot may lag while inputs are queued
#: bytes of frames a vehicle's link may hold undecoded (MavlinkLink ``inbox_bytes``, counted as
#: INBOX_OVERHEAD + each frame's): about 45 000 of a SITL's telemetry frames, 12 minutes of its
#: 65 frames/s behind a stalled worker; past it the vehicle's telemetry is refused at the door
#: (counted), its heartbeats, acks and status texts and other stations' frames kept an eighth more
INBOX_BYTES = 8 << 20
SWITCH_INTERVAL = 2e-4   # s: the GIL switch interval while a service runs (Python's default: 5 ms)
#: bytes: the largest message the service's own session reassembles (Zenoh's default: 1 GiB),
#: unless its zenoh config file sets one: what it reads is at most MAX_PAYLOAD (a bearing, a
#: request; MAVLink frames are smaller), so a larger message is refused, still answered and
#: counted, up to this, and past it dropped by Zenoh before it is whole (docs/configuration.md)
MAX_MESSAGE = 16 * MAX_PAYLOAD
#: what the service publishes; each key also answers a get with its latest sample(s)
PUBLISHED = ("estimate", "plan", "diagnostics")


def zenoh_settings(config: ServiceConfig) -> ZenohSettings:
    """The service's Zenoh settings; with no ``zenoh_config`` file, ``$ZENOH_CONFIG`` names one."""
    return ZenohSettings.from_env(mode=config.zenoh_mode, listen=tuple(config.zenoh_listen),
                                  connect=tuple(config.zenoh_connect), config_file=config.zenoh_config or None,
                                  multicast_scouting=config.zenoh_multicast_scouting)


def _published_key(prefix: str, topic: str) -> str:
    return {"estimate": keys.estimate, "plan": keys.plan, "diagnostics": keys.diagnostics}[topic](prefix)



class _ZenohOutputs:
    def __init__(self, service: "Service") -> None:
        self.svc = service

    def publish(self, topic: str, payload: bytes) -> None:
        self.svc.publishers[topic].put(payload)
        self.svc.latest.remember(topic, payload)
        for listener in self.svc.listeners:
            try:
                listener(topic, payload)
            except Exception:   # noqa: BLE001 - an observer (a live view) must not stop the worker
                log.exception("output listener %r failed", listener)

    def send(self, vehicle: int, msg: Any) -> bool:
        """Send ``msg`` to ``vehicle``; False when withheld (another service on the prefix)."""
        if self.svc.other_services():   # two services on one prefix: neither commands (Service.health)
            self.svc.withheld += 1
            return False
        self.svc.links[vehicle].send(msg)
        return True

    def commands_sent(self) -> None:
        """Yield this CPU once after a target's put: Zenoh's transmit thread, woken by the
        put, was queued on it (Linux wakes a task on its waker's CPU) and would otherwise
        send the target only after the worker's publishing and bookkeeping
        (``benchmarks/loop.py``, alternating runs: the transport beyond the ping 0.20-0.22 ms
        with the yield, 0.31-0.32 without)."""
        os.sched_yield()


class Service:
    """robustloc's daemon (see module docstring). ``session``: reuse an open Zenoh
    session (tests, the demo); otherwise one is opened from the config. ``tlog_dir``:
    record each vehicle's MAVLink traffic, both ways, to ``<tlog_dir>/vehicle-<id>.tlog``.
    ``restore_progress``: told how far start()'s restore of the journal has got (ServiceCore)."""

    def __init__(self, config: ServiceConfig, session: zenoh.Session | None = None,
                 tlog_dir: str | Path | None = None, restore_progress: ProgressHook | None = None) -> None:
        self.config = config
        self.restore_progress = restore_progress
        self.tlog_dir = None if tlog_dir is None else Path(tlog_dir)
        self._tlogs: dict[int, TlogWriter] = {}   # vehicle -> its tlog
        self._own_session = session is None
        # everything that can refuse the start is checked before anything is written: the key
        # files (mode, size), the scenario, the Zenoh settings, the journal's path and its lock
        # (start() checks the prefix for another service, then removes what it created if a
        # later check, such as the journal's own vehicle set, refuses)
        if config.signing_key:
            load_key(config.signing_key)
        if config.bearing_key:
            PayloadKeys(config.bearing_key, config.vehicles)
        config.mission()
        if session is None:
            make_config(zenoh_settings(config))
        check_journal_path(config.journal)
        check_single_writer(config.journal)   # one writer: a second service fails here
        if self.tlog_dir is not None:
            check_creatable_dir(self.tlog_dir, "tlog directory")
        self.journal: Journal | None = None   # made by start(), once the session is open
        self.session = session
        self.links: dict[int, MavlinkLink] = {}
        self.publishers: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._pumps: list[threading.Thread] = []
        self._token = None
        self._instance_token = None
        #: what the links' counters say keeps a vehicle apart (signing, a full inbox)
        self.link_trouble = LinkTrouble(bool(config.signing_key))
        #: the other services on this prefix (none: commanding)
        self.others = OtherServices(config.prefix)
        self.withheld = 0   # commands not sent because another service was on the prefix
        self._stop = threading.Event()
        self._stopped = threading.Event()
        #: whether the worker loops (counted from its start, refreshed every loop)
        self.watchdog = Watchdog()
        #: what waits for the worker: its input queue, the counts beside it, push-back and being behind
        self.inputs = Inputs(MAX_QUEUE, MAX_QUEUE_BYTES, lambda: self._stop.is_set() or self.watchdog.ended)
        #: the queryables, a get they may not answer refused before their handler
        self.queryables = Queryables(config.prefix, self.inputs.put_nowait)
        #: the requests for the worker, in their lane (answered by it, or by their expiry)
        self.requests = Requests(self.inputs, self._refuse_query, self.worker_problems, lambda: len(self.order))
        #: starts and resumes waiting (on the worker) for the frames of their vehicles from before them
        self.order = CommandOrder(config.vehicles, self._undelivered_since, config.backlog_grace)
        #: the state and health snapshots reads are answered from (refreshed by the worker)
        self.snapshots = Snapshots()
        self.core: ServiceCore | None = None
        self._threads: list[threading.Thread] = []
        self.error: BaseException | None = None
        self._switch_interval: float | None = None
        #: where the session listens and connects, for an operator (see zenoh_session.describe)
        self.zenoh_where = "a session opened by the caller"
        #: the latest sample of each published topic, for a plain get of its key
        self.latest = LatestSamples(config.vehicles, self.inputs.put_nowait)
        #: vehicle -> monotonic s its autopilot's heartbeat last arrived (written by the link's callback)
        self._heard: dict[int, float] = {}
        self.drain_batch = DRAIN_BATCH
        #: called as listener(topic, payload) after each publish, on the worker: must only enqueue
        self.listeners: list[Any] = []
        # a bearing publisher's id -> its vehicle, the BEARING_SOURCES latest (any peer can make new ids)
        self._bearing_sources: collections.OrderedDict[str, int] = collections.OrderedDict()

    @property
    def dropped(self) -> int:
        """Inputs never handled (they came while the service stopped, or after its worker ended)."""
        return self.inputs.dropped

    @property
    def pushed_back(self) -> int:
        """Samples that waited for room in the worker's queue (none lost)."""
        return self.inputs.pushed_back

    def behind_until(self) -> float:
        """inf while the service is behind on its input, else when it last caught up (:meth:`Inputs.behind_until`)."""
        return self.inputs.behind_until()

    def _heartbeats_waiting(self, vehicle: int) -> tuple[float, ...]:
        """The arrivals of ``vehicle``'s autopilot heartbeats still undecoded on its link's
        thread (:meth:`MavlinkLink.undelivered_heartbeats`), () without a link."""
        link = self.links.get(vehicle)
        return () if link is None else link.undelivered_heartbeats()

    def _undelivered_since(self, vehicle: int) -> float | None:
        """The arrival (monotonic s) of the oldest frame of ``vehicle`` its link has not handed on (None: none)."""
        link = self.links.get(vehicle)
        return None if link is None else link.undelivered_since()

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> "Service":
        created = _absent(self._start_files())
        try:
            if self.session is None:
                settings = zenoh_settings(self.config)
                self.session = open_session(settings, max_message=MAX_MESSAGE)
                self.zenoh_where = describe(settings)
            self.others.refuse(self.session)   # before anything is written
            if self.tlog_dir is not None:
                make_dir(self.tlog_dir, "tlog directory")
            self.journal = Journal(self.config.journal, exclusive=True)
            p = self.config.prefix
            signing = None
            if self.config.signing_key:
                signing = SigningConfig(key_file=self.config.signing_key)
            for v in self.config.vehicles:
                # decoded on the link's thread, never on Zenoh's; an inbox bounded in bytes only:
                # Zenoh's callback never waits, and what it delivered within the bound is never
                # lost (the link's thread waits for room in the worker's queue instead: Inputs.put)
                link = MavlinkLink(self.session, v, side="gcs", prefix=p, source_system=self.config.system_id,
                                   source_component=self.config.component_id, signing=signing,
                                   recv_queue=False, inbox_size=0, inbox_bytes=INBOX_BYTES)
                self.links[v] = link
                link.watch_heartbeats(self.config.autopilot_component)   # its heartbeats noted as they arrive
                link.add_callback(lambda msg, v=v: self._on_mavlink(v, msg))
                # another ground station's commands on the same key: the operator takes over
                link.add_peer_callback(lambda msg, v=v: self._on_station(v, msg))
                if self.tlog_dir is not None:
                    self._tlogs[v] = self._open_tlog(v)   # its own thread writes the file
                    link.add_frame_tap(self._tlogs[v].write)
            for topic in PUBLISHED:
                self._declare_published(topic)
            self.core = ServiceCore(self.config, self.journal, _ZenohOutputs(self),
                                    restore_progress=self.restore_progress)
            self.core.heard = self._heard
            self.core.behind_until = self.behind_until
            self.core.undelivered_since = self._undelivered_since
            self.core.untaken_since = self.order.untaken_since
            self.core.heartbeats_waiting = self._heartbeats_waiting
            self.core.counter_sources.append(self._link_counters)
            # history + recovery: bearings the vehicles published while this service was down
            # (or a link was cut) are fetched from their publishers' caches; the core skips
            # those already in the journal (bearing.already_journaled)
            # the callback only sizes a sample and hands it to the pump's channel (bounded in
            # samples, each at most MAX_PAYLOAD bytes: a larger one is passed on unread, as its
            # size). zenoh-python calls it from a thread of its own, behind a queue of up to 256
            # whole samples (Callback's default indirect=True): while both are full, those wait
            # in full, so the bytes held are at most BEARING_CHANNEL x MAX_PAYLOAD + 256 samples
            self._bearings, self._bearings_ended = queue.Queue(BEARING_CHANNEL), threading.Event()
            bearings = zenoh.ext.declare_advanced_subscriber(
                self.session, f"{p}/*/bearing",
                zenoh.handlers.Callback(self._on_bearing_sample, self._end_bearings),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
                recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
            # bearings lost in transit that the sensor's cache no longer held: counted, named by
            # health (the listener is undeclared before its subscriber)
            self._subs += [bearings.sample_miss_listener(self._on_bearing_miss), bearings]
            pump = threading.Thread(target=self._pump_bearings, name="service-bearings", daemon=True)
            pump.start()
            self._pumps.append(pump)
            # the snapshots a read is answered from, before the first read can come: a state read
            # answered in between had no vehicles, mission or config (an empty object)
            self._refresh_snapshots()
            for name in keys.SERVICE_QUERYABLES:
                self.queryables.declare(self.session, keys.service_queryable(p, name),
                                        lambda q, name=name: self._on_query(name, q))
            # a put (or delete) on a queryable's key does nothing: refused and counted, so a client
            # that puts its request instead of a get with a payload sees why nothing happened
            self._subs.append(self.session.declare_subscriber(f"{p}/service/**", self._on_put_to_queryable))
            self._watch_other_services()
            self._token = self.session.liveliness().declare_token(keys.liveliness_service(p))
            self._instance_token = self.session.liveliness().declare_token(
                keys.liveliness_service_instance(p, str(self.session.zid())))
        except BaseException:
            self._teardown()
            _remove(created)   # a refused start leaves nothing behind
            raise
        # the journal's writer and the Zenoh callbacks need the GIL for a few microseconds
        # while the worker computes; with Python's default 5 ms interval they may wait up to
        # that long behind it (the writer's fsync would then start late), so the process
        # switches at 0.2 ms while a service runs (restored by stop())
        if self._switch_interval is None:
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL))
        pin_mmap_threshold()
        for target, name in ((self._work, "service-worker"), (self._heartbeat, "service-heartbeat")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info("service up: prefix %s vehicles %s criterion %s journal %s", self.config.prefix,
                 list(self.config.vehicles), self.config.criterion, self.config.journal)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the current update, flush the journal, close everything (idempotent)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads = []
        self._teardown()
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None

    def _teardown(self) -> None:
        self.queryables.close()
        for q in self._subs:
            try:
                q.undeclare()
            except zenoh.ZError:
                pass
        self._subs = []
        for t in self._pumps:   # their channels ended with the subscribers
            t.join(5)
        self._pumps = []
        for handle in (self._token, self._instance_token):
            if handle is not None:
                try:
                    handle.undeclare()
                except zenoh.ZError:
                    pass
        self._token = self._instance_token = None
        self.others.close()
        for link in self.links.values():
            link.close()
        self.links = {}
        deadline = time.monotonic() + CLOSE_TIMEOUT   # all the tlogs together, however many stall
        for tlog in self._tlogs.values():
            tlog.close(max(0.0, deadline - time.monotonic()))
        self._tlogs = {}
        for pub in self.publishers.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self.publishers = {}
        if self.journal is not None:
            self.journal.close()
            self.journal = None
        if self._own_session and self.session is not None:
            self.session.close()
            self.session = None
        self._stopped.set()

    def __enter__(self) -> "Service":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def add_listener(self, listener: Any) -> None:
        """Call ``listener(topic, payload)`` with every estimate, plan and diagnostics the
        service publishes (the bytes put on Zenoh), from the worker thread: it must return
        at once (enqueue). A live view (service.foxglove) is one."""
        self.listeners.append(listener)

    def snapshot(self) -> dict[str, Any]:
        """The latest ``service/state`` snapshot (a copy; refreshed by the worker, no GTSAM)."""
        return self.snapshots.state()

    def health(self) -> dict[str, Any]:
        """The ``service/health`` reply, as a get would have it, computed now: the worker's
        last snapshot, with whatever stops the service from working now (the worker not
        alive, the journal writer stalled, another service on the prefix) leading its
        reasons, and the ages as of now."""
        health = self.snapshots.health()
        core = self.core
        if core is None:
            return health
        others = self.other_services()
        problems = self.worker_problems() + [
            f"another service on prefix {self.config.prefix} (zenoh id {zid}): no command is sent until it goes"
            for zid in others] + list(self.signing_problems().values()) + self.inbox_problems()
        now = core.clock()
        last = core.last_update_wall
        return health_now(health, problems, self.worker_alive(), now - core.started_wall,
                          None if last is None else now - last, other_services=others)

    def worker_problems(self) -> list[str]:
        """Why the worker is not working now (empty when it is): it has not looped for
        WATCHDOG s, or it ended; the journal writer has had a write waiting that long."""
        out = []
        if self.watchdog.ended:
            out.append(f"the worker is not alive (it ended: {self.error!r})")
        elif not self.worker_alive():
            out.append(f"the worker is not alive (it has not looped for {self.watchdog.age():.1f} s)")
        journal = self.journal
        waiting = None if journal is None else journal.write_waiting_s()
        if waiting is not None and waiting > WATCHDOG:
            out.append(f"the journal writer (pid {journal.writer_pid}) has not made a write durable "
                       f"for {waiting:.1f} s")
        return out

    def inbox_problems(self) -> list[str]:
        """The vehicles whose link's inbox refused frames lately (:meth:`LinkTrouble.inbox`)."""
        return self.link_trouble.inbox(self.links)

    def signing_problems(self) -> dict[int, str]:
        """Vehicles MAVLink 2 signing keeps apart from the service, and why (:meth:`LinkTrouble.signing`)."""
        return self.link_trouble.signing(self.links, self.snapshot().get("vehicles", {}))

    def other_services(self) -> list[str]:
        """Zenoh ids of the other services whose liveliness token is on this prefix."""
        return self.others.zids()

    def _start_files(self) -> list[Path]:
        """What start() may create: the journal, its SQLite sidecars and lock, the tlog files,
        and the folders made for them (the tlog folder, the journal's, their parents)."""
        j = str(self.config.journal)
        files = [Path(j + suffix) for suffix in ("", "-wal", "-shm", ".lock")]
        folders = [Path(j).parent]
        if self.tlog_dir is not None:
            files += [self.tlog_dir / f"vehicle-{v}.tlog" for v in self.config.vehicles]
            folders.append(self.tlog_dir)
        # the folders and the parents made for them, deepest first (removed only if empty)
        made = sorted({q for f in folders for q in (f, *f.parents)}, key=lambda q: len(q.parts), reverse=True)
        return files + made

    def _watch_other_services(self) -> None:
        """Follow the other services' tokens on this prefix (:meth:`OtherServices.watch`)."""
        self.others.watch(self.session)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the mission is completed or stopped (True) or ``timeout`` s pass."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set():
            state = self.snapshot().get("mission", {}).get("state")
            if state in ("completed", "stopped"):
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            self._stop.wait(0.05)
        return True

    def _open_tlog(self, vehicle: int) -> TlogWriter:
        try:
            self.tlog_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the tlog directory {self.tlog_dir}: {exc}") from exc
        return TlogWriter(self.tlog_dir / f"vehicle-{vehicle}.tlog")

    def worker_alive(self) -> bool:
        """The worker has looped within the last WATCHDOG s, or has not started yet (:class:`Watchdog`)."""
        return self.watchdog.alive()

    def waiting_for(self) -> list[int]:
        """Vehicles the service has no live link to (no heartbeat yet, or lost)."""
        vehicles = self.snapshot().get("vehicles", {})
        return [v for v, d in vehicles.items() if d.get("link") in (Link.WAITING, Link.LOST)]

    def waiting_report(self) -> str | None:
        """One line for an operator while a vehicle is not heard from (None when all are):
        which vehicles, the keys their heartbeat is awaited on, where the session listens
        and connects, and how many Zenoh peers and routers it has."""
        waiting = self.waiting_for()
        signing = self.signing_problems()
        if not waiting and signing:   # heard, but its commands dropped
            return "; ".join(signing.values())
        if not waiting or self.session is None:
            return None
        info = self.session.info
        p = self.config.prefix
        vehicles = self.snapshot().get("vehicles", {})
        others = "".join(f" (frames of system {', '.join(map(str, vehicles[v]['other_systems']))} come on vehicle "
                         f"{v}'s key: is its SYSID_THISMAV {v}?)" for v in waiting
                         if vehicles.get(v, {}).get("other_systems"))
        others += "".join(f" (frames of component {', '.join(map(str, vehicles[v]['other_components']))} of system "
                          f"{v} come, none of them its autopilot's)" for v in waiting
                          if vehicles.get(v, {}).get("other_components"))
        others += "".join(f" (component {c} of system {v} heartbeats as an autopilot: autopilot_component = {c} "
                          "if it is the vehicle's)"
                          for v in waiting for c in vehicles.get(v, {}).get("other_autopilots", ()))
        others += "".join(f" (vehicle {v}'s heartbeat says {vehicles[v]['not_rover']}: the service drives ArduPilot "
                          "Rovers only)" for v in waiting if vehicles.get(v, {}).get("not_rover"))
        others += "".join(f" (vehicle {v} lost: its last heartbeat {vehicles[v]['heartbeat_age']:.0f} s ago; "
                          "nothing is sent to it until it is heard again)" for v in waiting
                          if vehicles.get(v, {}).get("link") == Link.LOST
                          and vehicles[v].get("heartbeat_age") is not None)
        others += "".join(f" ({signing[v].removeprefix(f'vehicle {v}: ')})" for v in waiting if v in signing)
        return (f"waiting for the heartbeat of vehicle{'s' if len(waiting) > 1 else ''} "
                f"{', '.join(map(str, waiting))} on {', '.join(keys.mavlink_out(p, v) for v in waiting)}{others}; "
                f"zenoh {self.zenoh_where}; connected to {len(info.peers_zid())} peer(s), "
                f"{len(info.routers_zid())} router(s)")

    # -- what the service publishes, and a get of it -------------------------------------
    def _declare_published(self, topic: str) -> None:
        """An advanced publisher whose cache hands a late AdvancedSubscriber the latest
        sample (a plan per vehicle), and a queryable answering a plain get with the same."""
        key = _published_key(self.config.prefix, topic)
        depth = len(self.config.vehicles) if topic == "plan" else 1
        # miss detection without heartbeats: sequence numbers, so the cache works without
        # Zenoh timestamping
        self.publishers[topic] = zenoh.ext.declare_advanced_publisher(
            self.session, key, encoding=JSON, cache=zenoh.ext.CacheConfig(depth), publisher_detection=True,
            sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None))
        self.queryables.declare(self.session, key, lambda q, topic=topic, key=key: self.latest.answer(topic, key, q))

    # -- callbacks (enqueue only) ----------------------------------------------------------
    def _on_mavlink(self, vehicle: int, msg: Any) -> None:
        """A message of ``vehicle``'s link, on the link's thread, with its arrival (monotonic
        s, stamped by the link on Zenoh's thread as the sample came): its autopilot's
        heartbeat is noted as heard then, so a heartbeat waiting behind a burst of bearings
        still keeps the link alive (ServiceCore.tick); then it goes to the worker like every
        input, with its stamp (the vehicle's state is judged on when its messages came, not
        on when a worker behind on its input took them)."""
        link = self.links.get(vehicle)
        if link is None:   # a frame its link's thread still delivers after the service's teardown
            self.inputs.dropped += 1
            return
        arrived = link.arrived
        if msg.get_type() == "HEARTBEAT" and autopilot.from_autopilot(msg, vehicle, self.config.autopilot_component) \
                and autopilot.not_rover(msg) is None:   # what the worker takes as its heartbeat (handle_mavlink)
            self._heard[vehicle] = arrived
        # noted before it queues (the worker's queue may be full): a request that came after it waits for it
        self.order.handed_on(vehicle, arrived)
        self.inputs.put(("mavlink", vehicle, msg, link.late, arrived))

    def _on_station(self, vehicle: int, msg: Any) -> None:
        """Another node's message to ``vehicle`` (on the link's thread): only those that drive
        it go to the worker."""
        if autopilot.takeover_by(msg, vehicle) is not None:
            link = self.links.get(vehicle)
            if link is None:
                self.inputs.dropped += 1
                return
            self.order.handed_on(vehicle, link.arrived)
            self.inputs.put(("station", vehicle, msg, link.arrived))

    def _on_bearing_sample(self, sample: zenoh.Sample) -> None:
        """The bearing subscriber's callback: the sample to the pump's channel (this thread
        waits while it is full, as Zenoh's own channel did: nothing accepted is lost),
        or, larger than MAX_PAYLOAD, only its key and size: a flood of large bearings is
        refused unread, never held (the pump's channel bounds the bytes waiting)."""
        size = len(sample.payload)
        self._bearings.put(sample if size <= MAX_PAYLOAD else (str(sample.key_expr), size))

    def _end_bearings(self) -> None:
        """The bearing subscriber's drop (undeclared): the pump's channel ends once it is empty;
        this thread never waits on a full one."""
        self._bearings_ended.set()
        try:
            self._bearings.put_nowait(None)
        except queue.Full:
            pass

    def _on_bearing(self, sample: zenoh.Sample | tuple[str, int]) -> None:
        oversized = isinstance(sample, tuple)
        try:   # only the canonical key is a vehicle's (an ACL on it is not sidestepped by "01")
            vehicle = keys.bearing_vehicle(self.config.prefix, sample[0] if oversized else str(sample.key_expr))
        except InputError as exc:
            self.inputs.put(("refused", "bearing", str(exc)))
            return
        if oversized:   # refused by the worker, on the vehicle's key, as the intake refuses it
            self.inputs.put(("bearing_oversized", vehicle, sample[1]))
            return
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        if sample.source_info is not None:   # whose bearings a sample-miss event is about
            source = str(sample.source_info.source_id)
            self._bearing_sources[source] = vehicle
            self._bearing_sources.move_to_end(source)
            if len(self._bearing_sources) > BEARING_SOURCES:   # the longest silent is forgotten
                self._bearing_sources.popitem(last=False)
        self.inputs.put(("bearing", vehicle, sample.payload.to_bytes(), time.perf_counter(), attachment))

    def _on_bearing_miss(self, miss: Any) -> None:
        """Zenoh's sample-miss listener: bearings of one sensor it could not recover."""
        self.inputs.put_nowait(("missed", self._bearing_sources.get(str(miss.source)), miss.nb))

    def _pump_bearings(self) -> None:
        """Move bearings from the subscriber's channel to the worker's queue until it is
        undeclared (its drop then ends the channel). A sample it cannot read is one counted
        refusal: whatever a peer sends, the pump goes on (it alone feeds the worker bearings)."""
        while True:
            try:
                sample = self._bearings.get(timeout=BEARINGS_END_POLL)
            except queue.Empty:
                if self._bearings_ended.is_set():
                    return
                continue
            if sample is None:
                return
            try:
                self._on_bearing(sample)
            except Exception as exc:  # noqa: BLE001 - foreign input: refused, never the pump's end
                self.inputs.put(("refused", "bearing", f"unreadable bearing sample: {type(exc).__name__}: "
                                                     f"{str(exc)[:120]}"))

    def _on_put_to_queryable(self, sample: zenoh.Sample) -> None:
        """A sample put on ``<prefix>/service/**``, where only queryables are: nothing is done
        with it (its payload is not read); one counted refusal, ``rejected.put``."""
        what = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
        why = str(InputError(f"a {what} on {shown(str(sample.key_expr))} does nothing: the service's requests are "
                             "gets (a get with a payload is a write): nothing done"))
        self.inputs.put_nowait(("refused", "put", why))   # counted by the worker, which owns the counters

    def _on_query(self, name: str, query: zenoh.Query) -> None:
        size = 0 if query.payload is None else len(query.payload)
        if size > MAX_PAYLOAD:
            # refused unread at the door: a flood of large requests is neither copied nor held
            # for the worker (the lane would hold each until its turn); the reply is the one the
            # worker gave it (an ordinary reply, {"ok": false, ...})
            why = unread_refusal(name, size)
            reply_json(query, keys.service_queryable(self.config.prefix, name),
                       json.dumps({"ok": False, "error": why}).encode())
            query.drop()
            self.inputs.put_nowait(("refused", name, why))   # counted by the worker, which owns the counters
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        # reads, answered here and now (whatever the worker's backlog); a payload is the worker's (a write)
        if name in ("state", "health", "config") and not payload:
            if name == "health":
                body = self.health()
            else:
                body = self.snapshots.read(name)
            reply_json(query, keys.service_queryable(self.config.prefix, name), json.dumps(body).encode())
            return
        problems = self.worker_problems()
        if problems:   # nobody would answer it: say so now, and do nothing
            self._refuse_query(name, query, problems)
            return
        self.requests.put(name, query, payload)

    def _take_requests(self, core: ServiceCore) -> None:
        """Answer the requests that are due (:meth:`Requests.take_due`), in their order; the
        worker counts as alive with each (a stop behind many requests is taken by a live worker),
        its loop's gap (``worker_gap_max_s``) counting on."""
        while (item := self.requests.take_due()) is not None:
            try:
                self._handle(core, item, time.monotonic())
            finally:
                self.requests.in_hand = 0   # answered, or waiting in the command order
            self.watchdog.beat(loop=False)   # alive; its tick waits for this loop's end (gap_max)

    def _refuse_query(self, name: str, query: zenoh.Query, problems: list[str]) -> None:
        why = f"service/{name}: not answered, nothing done: {'; '.join(problems)}"
        refuse(query, why)
        query.drop()
        self.inputs.put_nowait(("refused", name, why))

    # -- worker --------------------------------------------------------------------------
    def _work(self) -> None:
        core = self.core
        try:
            self.watchdog.start()
            while not self._stop.is_set():
                self.watchdog.beat()
                try:
                    item = self.inputs.queue.get(timeout=WORKER_TICK)
                except queue.Empty:
                    item = None
                    self.inputs.caught_up_now()
                    # quiet for a tick: write the deferred plans now rather than with the next step
                    core.journal.flush_deferred()
                self._take_requests(core)   # those due before this input, and a stop or pause
                now = time.monotonic()
                if item is not None:
                    self._handle(core, item, now)
                    self.inputs.handled += 1
                    # drain what is already there before the periodic work (DRAIN_BATCH)
                    for _ in range(self.drain_batch):
                        self._take_requests(core)
                        if self.inputs.queue.empty():   # (one consumer: not empty, the get succeeds)
                            self.inputs.caught_up_now()
                            break
                        self._handle(core, self.inputs.queue.get_nowait(), time.monotonic())
                        self.inputs.handled += 1
                    else:
                        if not self.inputs.queue.empty():
                            self.inputs.fell_behind()   # a whole batch and more queued: behind until it drains
                    self._take_requests(core)
                while self.inputs.counts:
                    self._handle(core, self.inputs.counts.popleft(), time.monotonic())
                self._take_commands(core, time.monotonic())
                core.tick(time.monotonic())
                # inputs first: the snapshot waits for a quiet moment (at most SNAPSHOT_AGE s)
                if self.inputs.queue.empty() or time.monotonic() - self.snapshots.refreshed > SNAPSHOT_AGE:
                    self._refresh_snapshots()
            core.shutdown()   # stopping: leave no vehicle driving with nobody watching
            self._refresh_snapshots()
        except StorageError as exc:   # fail-stop on a known cause (disk full, I/O error): one line
            self.error = exc
            what = "the journal" if isinstance(exc, JournalError) else "the estimator's history file"
            log.error("service stopped: %s cannot write (%s); nothing more is accepted", what, exc)
        except BaseException as exc:  # noqa: BLE001 - reported, then the heartbeat stops
            self.error = exc
            log.exception("service worker died: %s", exc)
        finally:
            self.watchdog.end()
            self._drop_left()

    def _drop_left(self) -> None:
        """The worker has ended: what its queue (and the room beside it) still holds is never
        handled: counted ``dropped``; a request among it is answered with an error."""
        left = self.order.drain() + self.inputs.drain() + self.requests.drain()
        for item in left:
            if item is WAKE:
                continue
            if item[0] == "query":
                if item[4] is None or self.requests.take(item[4]) is not None:   # (None: taken already, waiting)
                    why = f"service/{item[1]}: not answered, nothing done: the service is stopping"
                    try:
                        refuse(item[2], why)
                        item[2].drop()
                    except zenoh.ZError:   # its querier gone, or the session closing
                        pass
            self.inputs.dropped += 1

    def _handle(self, core: ServiceCore, item: tuple, now: float) -> None:
        kind = item[0]
        try:
            if kind == "bearing":
                core.handle_bearing_payload(item[1], item[2], now, received=item[3], attachment=item[4])
            elif kind == "mavlink":
                if self.order:   # a request that arrived before this frame goes first
                    self._take_commands(core, now, before=(item[1], item[4]))
                try:
                    core.handle_mavlink(item[1], item[2], now, late=item[3], arrived=item[4])
                finally:
                    self.order.taken(item[1])
            elif kind == "station":
                if self.order:
                    self._take_commands(core, now, before=(item[1], item[3]))
                try:
                    core.handover.other_station(item[1], item[2], arrived=item[3])
                finally:
                    self.order.taken(item[1])
            elif kind == "query":
                arrived = self.requests.take(item[4])
                if arrived is not None:
                    self._request(core, item[1], item[2], item[3], arrived, now)
            elif kind == "bearing_oversized":
                core.refuse_oversized_bearing(item[1], item[2])
            elif kind == "refused":   # a request a callback refused at once: counted here
                core.reject(item[1], item[2])
            elif kind == "missed":
                core.bearings_missed(item[1], item[2], now)
            # WAKE: nothing (it woke the worker for a request)
        except StorageError:
            raise   # fail-stop: nothing more is accepted or commanded, the heartbeat stops
        except RobustlocError as exc:
            core.reject(kind, str(exc))

    def _request(self, core: ServiceCore, name: str, query: zenoh.Query, payload: bytes, arrived: float,
                 now: float) -> None:
        """A request taken off the queue. A start or resume hands vehicles to the service: it
        is taken once every frame of theirs that arrived before it has been (an operator's
        HOLD that came first is the operator's, taken before the hand-back; one that came
        after is a takeover after it), at most min(ORDER_WAIT, backlog_grace) s after it
        arrived; a start or resume after it waits behind it. A pause or stop takes control
        away: at once, with every start or resume waiting before it. Any other (a read, a
        config change, a request refused) is answered now."""
        vehicles = core.command_order(name, payload)
        if vehicles is None:
            self._answer(core, name, query, payload)
            return
        if vehicles == ():   # a pause or stop: nothing it does waits for a vehicle's frames
            self._take_commands(core, now, cut_short=True)
            self._answer(core, name, query, payload)
            return
        self.order.wait(arrived, vehicles, name, query, payload, now)
        self._take_commands(core, now)

    def _take_commands(self, core: ServiceCore, now: float, cut_short: bool = False,
                       before: tuple[int, float] | None = None) -> None:
        """Answer the starts and resumes whose wait is over (:meth:`CommandOrder.due`)."""
        for name, query, payload, waited in self.order.due(core.counters, now, cut_short, before):
            self._answer(core, name, query, payload, waited=waited)

    def _answer(self, core: ServiceCore, name: str, query: zenoh.Query, payload: bytes,
                waited: dict[str, Any] | None = None) -> None:
        reply = core.request(name, payload)
        if waited is not None and reply.get("ok"):
            reply["mission"]["waited"] = waited
        body = json.dumps(reply).encode()
        # read your writes: a state or health query sent after this reply sees the change
        # (the snapshots are otherwise refreshed when the input queue is quiet)
        self._refresh_snapshots()
        reply_json(query, keys.service_queryable(self.config.prefix, name), body)
        query.drop()   # finalise now: the querier's get() returns at once, not when the object is freed

    def _link_counters(self) -> dict[str, int]:
        """Bad frames the MAVLink links dropped (bad CRC, garbage, ...), frames a stalled
        tlog could not keep, for diagnostics."""
        out = {}
        for v, link in list(self.links.items()):
            for name, n in link.stats.items():
                if n and name not in ("received", "sent", "sent_raw"):
                    out[f"link.{v}.{name}"] = n
        for v, tlog in list(self._tlogs.items()):   # frames the tlog's disk could not keep up with
            if tlog.dropped:
                out[f"tlog.{v}.dropped"] = tlog.dropped
            if tlog.failed:
                out[f"tlog.{v}.failed"] = tlog.failed
        if self.dropped:
            out["queue.dropped"] = self.dropped
        if self.pushed_back:
            out["queue.pushed_back"] = self.pushed_back
        if self.requests.ahead:
            out["queue.requests_ahead"] = self.requests.ahead
        if self.withheld:
            out["command.withheld_other_service"] = self.withheld
        return out

    def _refresh_snapshots(self) -> None:
        core = self.core
        if core is None:
            return
        state = core.state()
        state["dropped"] = self.dropped
        state["pushed_back"] = self.pushed_back
        state["behind"] = self.inputs.behind
        state["commands_waiting"] = len(self.order)   # starts and resumes waiting for frames before them
        state["worker_gap_max_s"] = round(self.watchdog.gap_max, 3)
        # each link's counters, and how many of its samples wait to be decoded (and the most that did)
        state["links"] = {v: {**link.stats, **link.backlog} for v, link in self.links.items()}
        health = core.health(worker_alive=True)
        self.snapshots.take(state, health)

    # -- heartbeat -----------------------------------------------------------------------
    def _heartbeat(self) -> None:
        while True:
            self.requests.expire(time.monotonic())
            # silent while the worker is unhealthy, so the vehicle's GCS failsafe acts
            if self.worker_alive():
                for link in list(self.links.values()):
                    try:
                        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))  # ONBOARD_CONTROLLER, INVALID, ACTIVE
                    except RobustlocError as exc:
                        log.warning("heartbeat to vehicle %d failed: %s", link.vehicle, exc)
            if self._stop.wait(1.0):
                return


def _absent(paths: list[Path]) -> list[Path]:
    """Those of ``paths`` that do not exist now."""
    return [p for p in paths if not os.path.lexists(p)]


def _remove(paths: list[Path]) -> None:
    """Remove ``paths`` (files, then empty folders) where they exist now: of the paths
    :func:`_absent` found missing before a start, those the start made. One that is still
    missing is left alone (on a read-only file system its unlink fails with EROFS, not
    ENOENT)."""
    for p in paths:
        if not os.path.lexists(p):
            continue
        try:
            p.rmdir() if p.is_dir() and not p.is_symlink() else p.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:   # a folder something else wrote into: left as it is
            log.warning("cannot remove %s after the refused start: %s", p, exc.strerror or exc)
