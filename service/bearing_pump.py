"""The bearings' way in: Zenoh's subscriber, a channel, and the pump thread that moves them
to the worker's queue (service.daemon).

The subscriber's callback only sizes a sample and hands it to the pump's channel (bounded
in samples, each at most MAX_PAYLOAD bytes: a larger one is passed on unread, as its size),
so Zenoh's receiving thread does not even take the GIL for each of a burst; the pump reads
the vehicle from the key, the attachment and the publisher's id, and puts the bearing in
the worker's queue (waiting there while it is full: push-back, nothing lost).
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from typing import Any

import zenoh
import zenoh.ext

from robustloc.bridges import keys
from robustloc.errors import InputError
from robustloc.service.intake import MAX_PAYLOAD
from robustloc.service.worker import Inputs

#: bearings (each at most MAX_PAYLOAD bytes) the pump's channel holds (see BearingPump._on_bearing_sample)
BEARING_CHANNEL = 4096
BEARINGS_END_POLL = 0.5   # s: how often the pump looks for its subscriber's end while its channel is empty
#: bearing publishers (Zenoh source ids) whose vehicle the sample-miss listener can name: the
#: latest heard; a miss of one forgotten is counted without its vehicle ("a sensor")
BEARING_SOURCES = 4096


class BearingPump:
    """``<prefix>/*/bearing``'s advanced subscriber, its channel and its pump thread, into
    ``inputs`` (the worker's queue). :meth:`subscribe` declares it and starts the thread;
    the subscriber's undeclaration ends the channel, and :meth:`join` waits for the pump."""

    def __init__(self, prefix: str, inputs: Inputs) -> None:
        self.prefix = prefix
        self.inputs = inputs
        # a bearing publisher's id -> its vehicle, the BEARING_SOURCES latest (any peer can make new ids)
        self._bearing_sources: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._pumps: list[threading.Thread] = []

    def subscribe(self, session: zenoh.Session) -> list[Any]:
        """Declare the subscriber and start the pump; returns what to undeclare, in order
        (the sample-miss listener before its subscriber)."""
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
            session, f"{self.prefix}/*/bearing",
            zenoh.handlers.Callback(self._on_bearing_sample, self._end_bearings),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
        # bearings lost in transit that the sensor's cache no longer held: counted, named by
        # health (the listener is undeclared before its subscriber)
        subs = [bearings.sample_miss_listener(self._on_bearing_miss), bearings]
        pump = threading.Thread(target=self._pump_bearings, name="service-bearings", daemon=True)
        pump.start()
        self._pumps.append(pump)
        return subs

    def join(self) -> None:
        """Wait for the pump (its channel ended with the subscriber)."""
        for t in self._pumps:
            t.join(5)
        self._pumps = []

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
            vehicle = keys.bearing_vehicle(self.prefix, sample[0] if oversized else str(sample.key_expr))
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
