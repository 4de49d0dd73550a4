"""The worker's parts, each owned by :class:`~robustloc.service.daemon.Service` with the
state it alone uses (the daemon's module docstring has the threads they serve).

- :class:`Watchdog`: whether the worker loops (the heartbeat, health and the requests
  the worker would answer read it).
"""

from __future__ import annotations

import math
import time

#: s: the worker is not alive (the heartbeat stops) if it has not looped for this long
WATCHDOG = 2.0


class Watchdog:
    """The worker's liveness, counted from the worker's start: before it (a long journal
    restore in Service.start) nothing has stalled, so nothing is refused for it. The
    worker beats once per loop; it is alive while its last beat is under WATCHDOG s old,
    and not once it has ended."""

    def __init__(self) -> None:
        #: monotonic s of the worker's last loop (None: it has not started; -inf: it ended)
        self.last: float | None = None
        #: longest s between two of the worker's loops (an update, a tick's wait, the machine's
        #: scheduling): how late a verdict the worker gives at its ticks can come
        self.gap_max = 0.0

    def start(self) -> None:
        """The worker starts: its watchdog counts from now."""
        self.last = time.monotonic()

    def beat(self) -> None:
        """The worker loops."""
        now = time.monotonic()
        if self.last is not None:
            self.gap_max = max(self.gap_max, now - self.last)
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
