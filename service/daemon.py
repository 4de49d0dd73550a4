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
``Watchdog``) and its loop (service/worker_loop.py: ``WorkerLoop``), the vehicles' links
(service/vehicle_links.py: ``VehicleLinks``), the bearings' pump (service/bearing_pump.py:
``BearingPump``), what reads are answered from (service/snapshots.py), the queryables'
refusals before their handlers (service/queryables.py) and what health watches besides
(service/watches.py: ``OtherServices``, ``LinkTrouble``, the waiting line).

``Service`` is a context manager; ``stop()`` (also on SIGTERM / Ctrl-C in ``serve``)
finishes the current update, flushes the journal and closes the session.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.signing import PayloadKeys, load_key
from robustloc.bridges.tlog import TlogWriter
from robustloc.bridges.zenoh_session import ZenohSettings, describe, make_config, open_session
from robustloc.errors import InputError, shown
from robustloc.service.api import health_now, unread_refusal
from robustloc.service.bearing_pump import (  # noqa: F401 - the constants re-exported
    BEARING_CHANNEL, BEARING_SOURCES, BEARINGS_END_POLL, BearingPump)
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.heap import pin_mmap_threshold
from robustloc.service.intake import MAX_PAYLOAD
from robustloc.service.journal import (
    Journal,
    check_creatable_dir,
    check_journal_path,
    check_single_writer,
    make_dir,
)
from robustloc.service.recovery import ProgressHook
from robustloc.service.vehicles import Link
from robustloc.service.queryables import JSON, Queryables, refuse, reply_json
from robustloc.service.snapshots import LatestSamples, Snapshots
from robustloc.service.watches import LinkTrouble, OtherServices, waiting_line
from robustloc.service.worker import WATCHDOG, CommandOrder, Inputs, Requests, Watchdog
from robustloc.service.vehicle_links import VehicleLinks
from robustloc.service.worker_loop import SNAPSHOT_AGE, WORKER_TICK, WorkerLoop  # noqa: F401 - re-exported

log = logging.getLogger(__name__)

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
        self.svc.vehicle_links.links[vehicle].send(msg)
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
        self._own_session = session is None
        self._check_before_start()
        self.journal: Journal | None = None   # made by start(), once the session is open
        self.session = session
        self.publishers: dict[str, Any] = {}
        self._subs: list[Any] = []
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
        self.order = CommandOrder(config.vehicles, lambda v: self.vehicle_links._undelivered_since(v),
                                  config.backlog_grace)
        #: the vehicles' MAVLink links and their tlogs (opened by start())
        self.vehicle_links = VehicleLinks(config, self.inputs, self.order, self.tlog_dir)
        self._heard = self.vehicle_links._heard   # (vehicle -> monotonic s its autopilot's heartbeat arrived)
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
        self.drain_batch = DRAIN_BATCH
        #: called as listener(topic, payload) after each publish, on the worker: must only enqueue
        self.listeners: list[Any] = []
        #: the bearings' subscriber, channel and pump thread, into the worker's queue
        self.bearing_pump = BearingPump(config.prefix, self.inputs)
        self._bearing_sources = self.bearing_pump._bearing_sources   # (a bearing publisher's id -> its vehicle)
        #: the worker thread's loop, over the parts above
        self.worker = WorkerLoop(self)

    def _check_before_start(self) -> None:
        """Everything that can refuse the start, checked before anything is written: the key
        files (mode, size), the scenario, the Zenoh settings, the journal's path and its lock
        (start() checks the prefix for another service, then removes what it created if a
        later check, such as the journal's own vehicle set, refuses)."""
        config = self.config
        if config.signing_key:
            load_key(config.signing_key)
        if config.bearing_key:
            PayloadKeys(config.bearing_key, config.vehicles)
        config.mission()
        if self._own_session:
            make_config(zenoh_settings(config))
        check_journal_path(config.journal)
        check_single_writer(config.journal)   # one writer: a second service fails here
        if self.tlog_dir is not None:
            check_creatable_dir(self.tlog_dir, "tlog directory")

    @property
    def links(self) -> dict[int, MavlinkLink]:
        """vehicle -> its MAVLink link (:class:`VehicleLinks`), while the service runs."""
        return self.vehicle_links.links

    @property
    def _tlogs(self) -> dict[int, TlogWriter]:
        return self.vehicle_links._tlogs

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
            self.vehicle_links.open(self.session, INBOX_BYTES)
            for topic in PUBLISHED:
                self._declare_published(topic)
            self.core = ServiceCore(self.config, self.journal, _ZenohOutputs(self),
                                    restore_progress=self.restore_progress)
            self.core.heard = self._heard
            self.core.behind_until = self.behind_until
            self.core.undelivered_since = self.vehicle_links._undelivered_since
            self.core.untaken_since = self.order.untaken_since
            self.core.heartbeats_waiting = self.vehicle_links._heartbeats_waiting
            self.core.counter_sources.append(self._link_counters)
            self._subs += self.bearing_pump.subscribe(self.session)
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
        for target, name in ((self.worker.run, "service-worker"), (self._heartbeat, "service-heartbeat")):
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
        self.bearing_pump.join()   # its channel ended with the subscriber
        for handle in (self._token, self._instance_token):
            if handle is not None:
                try:
                    handle.undeclare()
                except zenoh.ZError:
                    pass
        self._token = self._instance_token = None
        self.others.close()
        self.vehicle_links.close()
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
        return waiting_line(waiting, signing, self.snapshot().get("vehicles", {}), self.config.prefix,
                            self.zenoh_where, self.session.info)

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

    def _refuse_query(self, name: str, query: zenoh.Query, problems: list[str]) -> None:
        why = f"service/{name}: not answered, nothing done: {'; '.join(problems)}"
        refuse(query, why)
        query.drop()
        self.inputs.put_nowait(("refused", name, why))

    def _link_counters(self) -> dict[str, int]:
        """Bad frames the MAVLink links dropped (bad CRC, garbage, ...), frames a stalled
        tlog could not keep, for diagnostics."""
        out = self.vehicle_links.counters()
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
                self.vehicle_links.send_heartbeats()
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
