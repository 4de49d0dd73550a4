"""The worker's parts, each owned by :class:`~robustloc.service.daemon.Service` with the
state it alone uses (the daemon's module docstring has the threads they serve):

- :class:`Inputs`: the worker's input queue (:class:`InputQueue`), the counts kept beside
  it when it is full, push-back on the threads that hand inputs on, and whether the
  service is behind on its input;
- :class:`Requests`: the requests' lane, in arrival order, with the places a stop or pause
  alone may take (URGENT_RESERVE), each request stamped with the inputs put before it and
  answered by the worker or, after QUERY_TIMEOUT s, by its expiry (the starts and resumes
  the CommandOrder holds count in its MAX_REQUESTS);
- :class:`CommandOrder`: a start or resume taken after every frame of its vehicles that
  arrived before it (and before any that arrived after), at most ORDER_WAIT s late;
- :class:`Watchdog`: whether the worker loops (the heartbeat, health and the requests the
  worker would answer read it).

None of them answers a query or touches the core: the worker does, with what they hand it.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from robustloc.service.api import is_urgent

#: the daemon's logger: these parts are the daemon's, and its lines (an operator's filters on them) are as they were
log = logging.getLogger("robustloc.service.daemon")

#: s: the worker is not alive (the heartbeat stops) if it has not looped for this long
WATCHDOG = 2.0
INPUT_OVERHEAD = 512     # bytes counted for an input beside its payloads (the tuple, a decoded MAVLink message)
ENQUEUE_POLL = 0.1       # s between a waiting thread's checks that the worker still drains (else it drops)
#: s a request queued for the worker (a write, a mission status) waits before it is answered
#: with an error instead (the worker stuck: a stalled journal write); the client waits 10 s
QUERY_TIMEOUT = 5.0
#: requests waiting for the worker at most (each also waits at most QUERY_TIMEOUT s); the last
#: URGENT_RESERVE places are a stop's or a pause's only, so no flood of other requests holds one off
MAX_REQUESTS = 256
URGENT_RESERVE = 32
#: what wakes the worker for a request (an input of no content: nothing handled, never counted)
WAKE = ("wake",)
#: s at most a start or resume waits (and at most backlog_grace) for the frames of its
#: vehicles that arrived before it and are not taken yet (a link's thread behind): below
#: QUERY_TIMEOUT and the client's 10 s, so it is answered
ORDER_WAIT = 3.0


class InputQueue(queue.Queue):
    """The worker's input queue, bounded in inputs (``maxsize``) and in bytes (``max_bytes``:
    each input's bytes payloads plus INPUT_OVERHEAD): full at either bound, so what it holds
    is bounded whatever the inputs' size. An input larger than the byte bound still goes in
    when the queue is empty (nothing waits forever)."""

    def __init__(self, maxsize: int, max_bytes: int) -> None:
        super().__init__(maxsize)
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.puts = 0   # inputs ever put: a request waits for the worker to have handled those before it

    @staticmethod
    def cost(item: tuple) -> int:
        return INPUT_OVERHEAD + sum(len(x) for x in item if isinstance(x, (bytes, bytearray)))

    def _put(self, item: tuple) -> None:
        super()._put(item)
        self.bytes += self.cost(item)
        self.puts += 1

    def _get(self) -> tuple:
        item = super()._get()
        self.bytes -= self.cost(item)
        return item

    def _qsize(self) -> int:   # what put's full test reads: full at the byte bound too
        n = len(self.queue)
        return max(n, self.maxsize) if n and self.bytes >= self.max_bytes else n


class Inputs:
    """What waits for the worker: its queue (``maxsize`` inputs, ``max_bytes`` bytes), the
    counts beside it (:meth:`put_nowait`), and the push-back on the threads that hand
    inputs on (:meth:`put`). ``closed()``: True once nothing will take an input (the
    service stopping, or its worker ended); what comes then is counted ``dropped``. An input
    is checked against ``closed()`` and put in one step, which the worker's last
    :meth:`drain` does not interleave with: each lands before the drain (taken out, counted
    by the worker) or finds it done (counted here), never in a queue nobody reads."""

    def __init__(self, maxsize: int, max_bytes: int, closed: Callable[[], bool]) -> None:
        self.queue = InputQueue(maxsize, max_bytes)
        self.closed = closed
        #: counts that came while the queue was full (:meth:`put_nowait`), for the worker
        self.counts: collections.deque = collections.deque()
        self.max_counts = maxsize
        self.handled = 0        # inputs the worker took off its queue and handled
        self.dropped = 0        # inputs never handled (the service stopping, the worker ended)
        self.pushed_back = 0    # samples that waited for room in the queue (none lost)
        #: held while an input is checked against closed() and put, and while the worker's
        #: last drain takes what is left (then ``_drained``: nothing is put any more)
        self._put_lock = threading.Lock()
        self._drained = False
        # push-back (see put, behind_until): threads waiting for room now, the first wait since
        # the worker last found its queue empty, the last catch-up after one
        self._push_lock = threading.Lock()
        self._waiting = 0
        self._behind_since: float | None = None
        self._caught_up = -math.inf

    def put(self, item: tuple) -> None:
        """Hand an input to the worker, from the service's own threads (a link's, the bearing
        pump; never Zenoh's, which must not wait). When the queue is full this blocks until
        there is room: the link's inbox then holds its frames, and the bearing channel fills
        until Zenoh pushes back on a publisher declared with CongestionControl.BLOCK,
        instead of anything being dropped. It waits as long as the worker runs (a long
        update included); only a sample that comes while the service stops, or after its
        worker ended, is dropped (counted in ``dropped``). The service is *behind* from the
        first such wait until its worker next finds the queue empty (:meth:`behind_until`)."""
        if self._put_if_open(item):
            return
        with self._push_lock:
            self._waiting += 1
            self.pushed_back += 1
        self.fell_behind()
        q = self.queue
        try:
            while True:
                with q.not_full:   # wait for room (as Queue.put does), at most ENQUEUE_POLL s
                    if q._qsize() >= q.maxsize:
                        q.not_full.wait(ENQUEUE_POLL)
                if self._put_if_open(item):
                    return
        finally:
            with self._push_lock:
                self._waiting -= 1

    def _put_if_open(self, item: tuple) -> bool:
        """Put ``item`` unless the queue is full (False); closed (stopping, or the worker has
        ended), or drained: counted ``dropped`` instead (True)."""
        with self._put_lock:
            if self._drained or self.closed():
                self.dropped += 1
                return True
            try:
                self.queue.put_nowait(item)
                return True
            except queue.Full:
                return False

    def put_nowait(self, item: tuple) -> None:
        """Hand the worker a count (a refusal, bearings missed) without waiting (from Zenoh's
        thread): with its queue full, beside it (:attr:`counts`, taken at every loop); lost
        only if that too is full, or once the worker's last drain is done (counted in ``dropped``)."""
        with self._put_lock:
            if self._drained:
                self.dropped += 1
                return
            try:
                self.queue.put_nowait(item)
                return
            except queue.Full:
                pass
            if len(self.counts) < self.max_counts:
                self.counts.append(item)
            else:
                self.dropped += 1

    def wake(self) -> None:
        """Wake the worker for a request (when its queue is full it is not waiting)."""
        try:
            self.queue.put_nowait(WAKE)
        except queue.Full:
            pass

    def fell_behind(self) -> None:
        """The service is behind from now (unless it already was)."""
        with self._push_lock:
            if self._behind_since is None:
                self._behind_since = time.monotonic()

    @property
    def behind(self) -> bool:
        return self._behind_since is not None

    def behind_until(self) -> float:
        """math.inf while the service is behind on its input (since the worker last found
        its queue empty, a thread waited for room in it, inputs may then be waiting
        upstream, a vehicle's heartbeat among them; or the worker took a whole batch and
        found more), else the monotonic s it last caught up after being behind (-inf if
        it never was)."""
        return math.inf if self._behind_since is not None else self._caught_up

    def caught_up_now(self) -> None:
        """The worker found its queue empty: no longer behind, unless a thread waits."""
        if self._behind_since is None:
            return
        with self._push_lock:
            if self._waiting == 0 and self.queue.empty():
                self._behind_since, self._caught_up = None, time.monotonic()

    def drain(self) -> list[tuple]:
        """Take out what waits beside the queue and in it (the worker has ended), for good: an
        input handed on after this is counted ``dropped`` where it is handed on."""
        with self._put_lock:
            self._drained = True
            left = list(self.counts)
            self.counts.clear()
            while True:
                try:
                    left.append(self.queue.get_nowait())
                except queue.Empty:
                    return left


class Requests:
    """The requests waiting for the worker: each registered under an id with its arrival
    (until the worker or the expiry takes it: only the one that does answers it), and in the
    lane, in arrival order, stamped with the inputs put before it. ``refuse(name, query,
    problems)`` answers a request with an error (nothing done); ``problems()``: why the worker
    is not working now (empty when it is); ``also_waiting()``: the requests taken out of the
    lane that still wait for the worker (the starts and resumes of the CommandOrder), which
    hold a place in it."""

    def __init__(self, inputs: Inputs, refuse: Callable[[str, Any, list[str]], None],
                 problems: Callable[[], list[str]], also_waiting: Callable[[], int]) -> None:
        self.inputs = inputs
        self.refuse = refuse
        self.problems = problems
        self.also_waiting = also_waiting
        #: requests queued for the worker: id -> (monotonic s it arrived and queued, name, query); the worker or
        #: the expiry (the heartbeat thread) takes each out, and only the one that does answers it
        self.queries: dict[int, tuple[float, str, Any]] = {}
        self._queries_lock = threading.Lock()
        self.next_id = 0
        #: the lane, in arrival order: (inputs put before it, a stop or pause, name, query, payload,
        #: id); the worker takes each once it has handled the inputs put before it, and every one
        #: up to a stop or pause at its next step (:meth:`take_due`)
        self._lane: collections.deque = collections.deque()
        self._lane_lock = threading.Lock()
        self._urgent = 0   # stops and pauses in the lane
        #: the ids of the stops and pauses the worker took out of the lane and has not yet taken
        #: out of ``queries`` (:meth:`take`): not expired meanwhile either (:meth:`expire`)
        self._urgent_taken: set[int] = set()
        self.in_hand = 0   # 1 while the worker handles a request it took out of the lane (reset by it)
        self.ahead = 0     # requests taken ahead of inputs put before them (with a stop or pause)

    def __len__(self) -> int:
        return len(self._lane)

    def put(self, name: str, query: Any, payload: bytes) -> None:
        """Hand a request to the worker, to be answered by it or, after QUERY_TIMEOUT s, by
        its expiry (:meth:`expire`), stamped with its arrival (monotonic s, on Zenoh's
        thread, as a vehicle's frames are: MavlinkLink.arrived). On Zenoh's thread, which must
        not wait. It goes into the lane, taken by the worker in order with the inputs queued
        before it; a stop or pause (:func:`is_urgent`) at the worker's next step, ahead of
        them, and never refused for a full input queue (it only makes the service do less, so
        the inputs that came before it are as well handled after). Any other request that
        finds the worker's queue full, and any that finds the lane full (MAX_REQUESTS, the starts
        and resumes waiting for their vehicles' frames counted in it), is refused at once
        (nothing done, counted): ask again."""
        urgent = is_urgent(name, payload)
        with self._queries_lock:
            qid = self.next_id
            self.next_id += 1
            self.queries[qid] = (time.monotonic(), name, query)
        inputs = self.inputs.queue
        why = None
        with self._lane_lock:
            # the starts and resumes waiting for their vehicles' frames (also_waiting) wait for it too
            waiting = len(self._lane) + self.in_hand + self.also_waiting()
            if waiting >= MAX_REQUESTS - (0 if urgent else URGENT_RESERVE):
                why = f"{waiting} requests wait for the worker: ask again"
            elif not urgent and inputs.full():
                why = f"the worker is behind on its input ({inputs.qsize()} inputs queued): ask again"
            else:
                self._lane.append((inputs.puts, urgent, name, query, payload, qid))
                self._urgent += urgent
        if why is not None:
            if self.take(qid) is not None:
                self.refuse(name, query, [why])
            return
        self.inputs.wake()

    def take_due(self) -> tuple | None:
        """The oldest request that is due, as the worker's input ``("query", name, query,
        payload, id)`` (None: none is): one once every input put before it is handled, and,
        while a stop or pause waits, every one up to it at once (in their order). It is
        ``in_hand`` until the worker resets that (answered, or waiting in the CommandOrder)."""
        if not self._lane:
            return None
        with self._lane_lock:
            if not self._lane:
                return None
            after, urgent, name, query, payload, qid = self._lane[0]
            ahead = after > self.inputs.handled
            if ahead and not self._urgent:
                return None
            self._lane.popleft()
            self.in_hand = 1   # until it is answered or waits in the CommandOrder
            self._urgent -= urgent
            if urgent:
                self._urgent_taken.add(qid)
        if ahead:
            self.ahead += 1
        return ("query", name, query, payload, qid)

    def take(self, qid: int) -> float | None:
        """Take request ``qid`` to answer it: its arrival (monotonic s), None if it was answered
        already, by its expiry."""
        with self._queries_lock:
            taken = self.queries.pop(qid, None)
        if qid in self._urgent_taken:
            with self._lane_lock:
                self._urgent_taken.discard(qid)
        return None if taken is None else taken[0]

    def expire(self, now: float) -> None:
        """Answer with an error each request that has waited QUERY_TIMEOUT s for the worker
        (which then skips it: nothing is done); but a stop or pause only while the worker is
        not working (``problems()``): working, it takes one at its next step, after the
        requests before it, which expire as any (a flood ahead of a stop does not make it
        one more refusal)."""
        urgent = self._urgent_ids() if not self.problems() else set()
        with self._queries_lock:
            late = [qid for qid, (t, _n, _q) in self.queries.items() if now - t > QUERY_TIMEOUT and qid not in urgent]
            expired = [self.queries.pop(qid) for qid in late]
        if late:   # out of the lane too, so that expired requests hold no place in it
            gone = set(late)
            with self._lane_lock:
                kept = [r for r in self._lane if r[5] not in gone]
                self._urgent -= sum(r[1] for r in self._lane if r[5] in gone)
                self._lane = collections.deque(kept)
        for queued, name, query in expired:
            self.refuse(name, query, self.problems()
                        or [f"the worker has not taken it in {now - queued:.1f} s (behind on its input)"])

    def _urgent_ids(self) -> set[int]:
        """The ids of the stops and pauses in the lane, and of those the worker has just taken
        out of it (:meth:`take_due`) and not yet from ``queries`` (:meth:`take`)."""
        with self._lane_lock:
            return ({r[5] for r in self._lane if r[1]} if self._urgent else set()) | self._urgent_taken

    def drain(self) -> list[tuple]:
        """Take every request out of the lane, as the worker's inputs (the worker has ended)."""
        with self._lane_lock:
            left = [("query", name, query, payload, qid) for _a, _u, name, query, payload, qid in self._lane]
            self._lane.clear()
            self._urgent = 0
        return left


class CommandOrder:
    """Mission requests that hand vehicles to the service (a start, a resume), taken on the
    worker after every frame of their vehicles that arrived before them, and before any that
    arrived after. ``undelivered_since(vehicle)``: the arrival (monotonic s) of the oldest
    frame the vehicle's link has not handed on yet (None: none); ``grace``: the config's
    backlog_grace (s), which bounds the wait with ORDER_WAIT."""

    def __init__(self, vehicles: tuple[int, ...], undelivered_since: Callable[[int], float | None],
                 grace: float) -> None:
        self.undelivered_since = undelivered_since
        self.grace = grace
        #: vehicle -> arrivals (monotonic s, oldest first) of its link's inputs handed to the
        #: worker's queue and not taken yet: appended on the link's thread, taken by the worker
        self._link_inputs: dict[int, collections.deque] = {v: collections.deque() for v in vehicles}
        #: the requests waiting (:meth:`due`), oldest first, and the starts and resumes behind
        #: them: (arrived, vehicles, name, query, payload, monotonic s the worker took it off its queue)
        self._waiting: collections.deque = collections.deque()

    def __len__(self) -> int:
        return len(self._waiting)

    def handed_on(self, vehicle: int, arrived: float) -> None:
        """An input of ``vehicle``'s link that arrived at ``arrived`` goes to the worker (on
        the link's thread, before it queues: a request that came after it waits for it)."""
        self._link_inputs[vehicle].append(arrived)

    def taken(self, vehicle: int) -> None:
        """The oldest input of ``vehicle``'s link in the worker's queue has been taken."""
        inputs = self._link_inputs.get(vehicle)
        if inputs:
            inputs.popleft()

    def untaken_since(self, vehicle: int) -> float | None:
        """The arrival (monotonic s) of the oldest frame of ``vehicle`` the worker has not taken
        yet, on its link's thread or in the worker's queue (None: none)."""
        # the link first: a frame it hands on meanwhile is in _link_inputs by the time that is read
        oldest = self.undelivered_since(vehicle)
        inputs = self._link_inputs.get(vehicle)
        if inputs:
            oldest = inputs[0] if oldest is None else min(oldest, inputs[0])
        return oldest

    def taken_before(self, vehicle: int, arrived: float) -> bool:
        """Every frame of ``vehicle`` that arrived before ``arrived`` (monotonic s) has been
        taken by the worker: none waits on its link's thread nor in the worker's queue."""
        oldest = self.untaken_since(vehicle)
        return oldest is None or oldest > arrived

    def wait(self, arrived: float, vehicles: tuple[int, ...], name: str, query: Any, payload: bytes,
             now: float) -> None:
        """Request ``name`` (which arrived at ``arrived``, taken off the worker's queue ``now``)
        waits for the frames of ``vehicles`` that arrived before it."""
        self._waiting.append((arrived, vehicles, name, query, payload, now))

    def due(self, counters: Any, now: float, cut_short: bool = False,
            before: tuple[int, float] | None = None) -> Iterator[tuple[str, Any, bytes, dict[str, Any] | None]]:
        """The waiting requests (oldest first) whose vehicles' frames from before them have all
        been taken, or whose wait ran out (min(ORDER_WAIT, backlog_grace) s after its arrival),
        as (name, query, payload, waited) for the worker to answer; ``before`` (vehicle,
        arrival of an input of its link about to be taken): only those up to the last of the
        vehicle's that arrived before that input (it goes after them); ``cut_short``: all of
        them now (a pause or stop came). ``waited``: how long, for which vehicles, and whether
        every frame of theirs from before it was taken first (None: it did not wait); counted
        in ``counters``."""
        if not self._waiting:
            return
        bound = min(ORDER_WAIT, self.grace)
        while self._waiting:
            arrived, vehicles, name, query, payload, taken = self._waiting[0]
            late = [v for v in vehicles if not self.taken_before(v, arrived)]
            # an input that came after it (or after one behind it) is about to be taken: it goes
            # first (the vehicle's frames before it are all taken: this one is the oldest left)
            overtaken = before is not None and any(before[0] in c[1] and c[0] < before[1] for c in self._waiting)
            if not overtaken and (before is not None or (late and not cut_short and now - arrived <= bound)):
                return
            self._waiting.popleft()
            waited = None
            if now > taken or late:   # it waited (not answered as the worker took it)
                waited = {"s": round(now - arrived, 3), "vehicles": list(vehicles), "complete": not late}
                counters["mission.command_waited"] += 1
            if late:
                counters["mission.command_order_cut"] += 1
                why = ("a pause or stop came" if cut_short else
                       f"a frame of vehicle {before[0]} from after it came" if overtaken else f"waited {bound:g} s")
                log.warning("service/%s %s taken %.2f s after it arrived with frames of vehicles %s that arrived "
                            "before it not taken yet (%s): a change among them is taken after it", name,
                            payload[:80].decode("utf-8", "replace"), now - arrived, late, why)
            yield name, query, payload, waited

    def drain(self) -> list[tuple]:
        """Take every waiting request out, as the worker's inputs already taken off its queue
        (id None: answered by whoever takes it; the worker has ended)."""
        left = [("query", name, query, payload, None) for _a, _v, name, query, payload, _t in self._waiting]
        self._waiting.clear()
        return left


class Watchdog:
    """The worker's liveness, counted from the worker's start: before it (a long journal
    restore in Service.start) nothing has stalled, so nothing is refused for it. The
    worker beats once per loop; it is alive while its last beat is under WATCHDOG s old,
    and not once it has ended."""

    def __init__(self) -> None:
        #: monotonic s of the worker's last beat (None: it has not started; -inf: it ended)
        self.last: float | None = None
        #: monotonic s of the worker's last loop (its ticks come once a loop)
        self.loop_last: float | None = None
        #: longest s between two of the worker's loops since it started (an update, a tick's
        #: wait, the requests answered in one loop, the machine's scheduling): how late a
        #: verdict the worker gives at its ticks can come (service/state's ``worker_gap_max_s``)
        self.gap_max = 0.0

    def start(self) -> None:
        """The worker starts: its watchdog counts from now."""
        self.last = self.loop_last = time.monotonic()

    def beat(self, loop: bool = True) -> None:
        """The worker loops; ``loop`` False: it answered a request within a loop (alive, but
        its next tick still waits: ``gap_max`` counts from its last loop)."""
        now = time.monotonic()
        if loop:
            if self.loop_last is not None:
                self.gap_max = max(self.gap_max, now - self.loop_last)
            self.loop_last = now
        self.last = now

    def end(self) -> None:
        """The worker has ended, for good."""
        self.last = -math.inf

    @property
    def ended(self) -> bool:
        return self.last == -math.inf

    def age(self) -> float:
        """s since the worker last looped (0 before it started, inf once it ended)."""
        return 0.0 if self.last is None else time.monotonic() - self.last

    def alive(self) -> bool:
        """The worker has looped within the last WATCHDOG s, or has not started yet."""
        return self.age() < WATCHDOG
