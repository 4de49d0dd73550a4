"""What reads are answered from on Zenoh's thread, without the worker, each owned by
:class:`~robustloc.service.daemon.Service`:

- :class:`Snapshots`: the ``service/state`` and ``service/health`` the worker last took
  (replaced whole, never mutated: a reader holds the lock only to take them);
- :class:`LatestSamples`: the latest ``estimate``, ``plan`` (one per vehicle) and
  ``diagnostics`` the service published, for a plain get of their keys.
"""

from __future__ import annotations

import json
import math
import threading
import time
from typing import Any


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
    """topic -> {vehicle (plans) or 0: its latest payload}, newest last; replaced, never mutated."""

    def __init__(self) -> None:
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
