"""What reads are answered from on Zenoh's thread, without the worker, each owned by
:class:`~robustloc.service.daemon.Service`:

- :class:`Snapshots`: the ``service/state`` and ``service/health`` the worker last took
  (replaced whole, never mutated: a reader holds the lock only to take them);
- :class:`LatestSamples`: the latest ``estimate``, ``plan`` (one per vehicle) and
  ``diagnostics`` the service published, and the answer to a get of their keys.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from robustloc.bridges import keys
from robustloc.errors import InputError
from robustloc.service.api import read_only_refusal
from robustloc.service.queryables import refuse, reply_json


class Snapshots:
    """The worker's latest state and health snapshots, and when it took them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state: dict[str, Any] = {}
        self._health: dict[str, Any] = {}
        self.refreshed = -math.inf   # monotonic s the worker last took them

    def take(self, state: dict[str, Any], health: dict[str, Any]) -> None:
        """The worker's new snapshots (it gives them up: they are never mutated after)."""
        with self._lock:
            self._state, self._health = state, health
        self.refreshed = time.monotonic()

    def state(self) -> dict[str, Any]:
        """The latest state snapshot (a copy of its top level)."""
        with self._lock:
            return dict(self._state)

    def health(self) -> dict[str, Any]:
        """The latest health snapshot (a copy of its top level)."""
        with self._lock:
            return dict(self._health)

    def read(self, name: str) -> dict[str, Any]:
        """What a plain get of ``service/state`` or ``service/config`` is answered with."""
        with self._lock:
            return {"state": self._state, "config": self._state.get("config", {})}[name]


class LatestSamples:
    """topic -> {vehicle (plans) or 0: its latest payload}, newest last; replaced, never mutated.
    ``vehicles``: the service's; ``count(item)`` hands a refusal's count to the worker, which
    owns the counters, without waiting (Inputs.put_nowait)."""

    def __init__(self, vehicles: tuple[int, ...], count: Callable[[tuple], None]) -> None:
        self.vehicles = vehicles
        self.count = count
        self._latest: dict[str, dict[int, bytes]] = {}

    def remember(self, topic: str, payload: bytes) -> None:
        """Keep ``payload`` as the latest of ``topic`` (per vehicle for plans)."""
        slot = json.loads(payload)["vehicle"] if topic == "plan" else 0
        latest = {k: v for k, v in self._latest.get(topic, {}).items() if k != slot}
        latest[slot] = payload
        self._latest[topic] = latest

    def of(self, topic: str) -> dict[int, bytes]:
        """The latest of ``topic``: {vehicle (plans) or 0: payload}, newest last."""
        return self._latest.get(topic, {})

    def answer(self, topic: str, key: str, query: zenoh.Query) -> None:
        """The latest sample of ``topic``, under its own key: for plans one reply per
        vehicle, newest last (``?vehicle=N`` for one, N spelled as in the vehicle's keys; any
        other, or a vehicle the service does not have, is an error reply counted
        ``rejected.get``); no reply before the first sample. These are reads: a get with a
        payload (a write) is an error reply, counted ``rejected.<topic>``."""
        if query.payload is not None and len(query.payload):
            why = read_only_refusal(topic)
            refuse(query, why)
            self.count(("refused", topic, why))
            return
        latest = self.of(topic)
        want = None
        if topic == "plan":
            try:
                want = self.selected_vehicle(query.parameters)
            except InputError as exc:
                refuse(query, str(exc))
                self.count(("refused", "get", str(exc)))
                return
        for slot, payload in latest.items():
            if want is None or want == slot:
                reply_json(query, key, payload)

    def selected_vehicle(self, parameters: zenoh.Parameters) -> int | None:
        """The vehicle a plan selector's ``vehicle=N`` names (None: all); InputError if it
        names it twice, spells it otherwise than its keys do, or names no vehicle of the
        service."""
        given = [value for name, value in parameters if name == "vehicle"]
        if not given:
            return None
        vehicles = ", ".join(map(str, self.vehicles))
        if len(given) > 1:
            raise InputError(f"vehicle= is given {len(given)} times: name one vehicle (vehicles: {vehicles})")
        try:
            vehicle = keys.parse_vehicle(given[0])
        except InputError as exc:
            raise InputError(f"vehicle= names no vehicle of this service: {exc} (vehicles: {vehicles})") from None
        if vehicle not in self.vehicles:
            raise InputError(f"vehicle={vehicle} names no vehicle of this service (vehicles: {vehicles})")
        return vehicle
