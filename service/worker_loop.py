"""The worker's loop (service.daemon): the one thread that owns the core drains the queue.

Each loop takes the requests that are due, then an input and what is already queued behind
it (up to the service's ``drain_batch``), the counts beside a full queue, the starts and
resumes whose wait is over, then the core's periodic work (``ServiceCore.tick``) and, at a
quiet moment, the snapshots reads are answered from. A request is answered here, in order
with the inputs queued before it; when the loop ends, what is left is counted ``dropped``
and a request among it answered with an error.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from typing import TYPE_CHECKING, Any

import zenoh

from robustloc.bridges import keys
from robustloc.errors import RobustlocError, StorageError
from robustloc.service.core import ServiceCore
from robustloc.service.journal import JournalError
from robustloc.service.queryables import refuse, reply_json
from robustloc.service.worker import WAKE

if TYPE_CHECKING:
    from robustloc.service.daemon import Service

log = logging.getLogger("robustloc.service.daemon")   # the service's own lines, as they were

WORKER_TICK = 0.05       # s between periodic checks
SNAPSHOT_AGE = 0.1       # s the state/health snapshot may lag while inputs are queued


class WorkerLoop:
    """The worker thread's body (:meth:`run`) and how it hands each input to the core
    (:meth:`handle`), over the service's parts: its inputs, requests, command order and
    watchdog; the service's stop event, ``drain_batch`` and ``error`` are read and set on
    ``service``."""

    def __init__(self, service: "Service") -> None:
        self.svc = service
        self.inputs = service.inputs
        self.requests = service.requests
        self.order = service.order
        self.watchdog = service.watchdog

    def run(self) -> None:
        core = self.svc.core
        try:
            self.watchdog.start()
            while not self.svc._stop.is_set():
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
                    self.handle(core, item, now)
                    self.inputs.handled += 1
                    # drain what is already there before the periodic work (DRAIN_BATCH)
                    for _ in range(self.svc.drain_batch):
                        self._take_requests(core)
                        if self.inputs.queue.empty():   # (one consumer: not empty, the get succeeds)
                            self.inputs.caught_up_now()
                            break
                        self.handle(core, self.inputs.queue.get_nowait(), time.monotonic())
                        self.inputs.handled += 1
                    else:
                        if not self.inputs.queue.empty():
                            self.inputs.fell_behind()   # a whole batch and more queued: behind until it drains
                    self._take_requests(core)
                while self.inputs.counts:
                    self.handle(core, self.inputs.counts.popleft(), time.monotonic())
                self._take_commands(core, time.monotonic())
                core.tick(time.monotonic())
                # inputs first: the snapshot waits for a quiet moment (at most SNAPSHOT_AGE s)
                if self.inputs.queue.empty() or time.monotonic() - self.svc.snapshots.refreshed > SNAPSHOT_AGE:
                    self.svc._refresh_snapshots()
            core.shutdown()   # stopping: leave no vehicle driving with nobody watching
            self.svc._refresh_snapshots()
        except StorageError as exc:   # fail-stop on a known cause (disk full, I/O error): one line
            self.svc.error = exc
            what = "the journal" if isinstance(exc, JournalError) else "the estimator's history file"
            log.error("service stopped: %s cannot write (%s); nothing more is accepted", what, exc)
        except BaseException as exc:  # noqa: BLE001 - reported, then the heartbeat stops
            self.svc.error = exc
            log.exception("service worker died: %s", exc)
        finally:
            self.watchdog.end()
            self._drop_left()

    def _take_requests(self, core: ServiceCore) -> None:
        """Answer the requests that are due (:meth:`Requests.take_due`), in their order; the
        worker counts as alive with each (a stop behind many requests is taken by a live worker),
        its loop's gap (``worker_gap_max_s``) counting on."""
        while (item := self.requests.take_due()) is not None:
            try:
                self.handle(core, item, time.monotonic())
            finally:
                self.requests.in_hand = 0   # answered, or waiting in the command order
            self.watchdog.beat(loop=False)   # alive; its tick waits for this loop's end (gap_max)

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

    def handle(self, core: ServiceCore, item: tuple, now: float) -> None:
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
        self.svc._refresh_snapshots()
        reply_json(query, keys.service_queryable(self.svc.config.prefix, name), body)
        query.drop()   # finalise now: the querier's get() returns at once, not when the object is freed
