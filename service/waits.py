"""How long the service has waited for a vehicle's input, net of its own backlog and its
links' (``ServiceCore``'s part: :class:`InputWaits`).

A verdict on a vehicle's silence (its heartbeat lost, its target not reached, its bearing
not come, its frames from before a hand-back not taken) is not given while what it waits
for may still be queued: behind the service's own push-back (the time it was behind on its
input does not count, at most ``backlog_grace`` s of it), or undecoded on the vehicle's
link's thread (a frame that arrived before the deadline and is not decoded yet holds the
verdict, at most ``backlog_grace`` s past the deadline).
"""

from __future__ import annotations

import bisect
from typing import TYPE_CHECKING

from robustloc.service.vehicles import VehicleState

if TYPE_CHECKING:
    from robustloc.service.core import ServiceCore


class InputWaits:
    """The waits of ``core`` (its config, its ``behind_until``, ``undelivered_since`` and
    ``untaken_since``, read at each call: the transport sets them after the core is made)."""

    def __init__(self, core: "ServiceCore") -> None:
        self.core = core

    def waited(self, since: float, now: float) -> float:
        """Clock s waited for a vehicle's input since ``since``, not counting the time the
        service was behind on its input after it (:attr:`ServiceCore.behind_until`: that input may be
        held upstream by its own push-back), at most ``backlog_grace`` s of it."""
        return now - max(since, min(self.core.behind_until(), since + self.core.config.backlog_grace))

    def heartbeat_undecoded(self, oldest: float | None, heard: float, now: float) -> bool:
        """A heartbeat that arrived in time may still wait on its link's thread (its inbox
        deep: a burst, a thread short of CPU): a frame that arrived before ``heard`` +
        heartbeat_timeout is not decoded yet. Its frames are decoded in arrival order, so once
        every one of them is, a silence past the timeout is sure. Held at most
        ``backlog_grace`` s past the timeout, as the service's own backlog (:meth:`waited`).

        ``oldest`` is the link's :attr:`ServiceCore.undelivered_since` read *before* ``heard``: every
        heartbeat that arrived before it was then decoded, so ``heard`` is at least as new as
        each of them. Read the other way round, the thread may drain its inbox between the two
        (a heartbeat read, then nothing undecoded) and a stale ``heard`` is judged silent."""
        return self.undecoded_by(oldest, heard + self.core.config.heartbeat_timeout, now)

    def heard_through(self, waiting: tuple[float, ...], heard: float) -> float:
        """The last heartbeat known to have arrived with no silence of heartbeat_timeout
        since ``heard``: ``heard``, or a later one among ``waiting`` (the arrivals, oldest
        first, of heartbeats that came and wait undecoded on the link's thread, read *before*
        ``heard`` as for :meth:`heartbeat_undecoded`), each within heartbeat_timeout of the
        one before. The vehicle was not silent then, however long the service itself was
        behind (its worker in a long update, its link's thread waiting for room in the queue);
        its silence counts from there. Read from the frames' headers only: one that turns out
        bad is dropped when its turn comes and leaves ``waiting`` then."""
        for arrived in waiting[bisect.bisect_right(waiting, heard):]:
            if arrived > heard + self.core.config.heartbeat_timeout:
                break
            heard = arrived
        return heard

    def undecoded_before(self, vs: VehicleState, deadline: float, now: float) -> bool:
        """A frame of ``vs`` that arrived before ``deadline`` (clock s) is not decoded yet on
        its link's thread (:attr:`ServiceCore.undelivered_since`): what a verdict due at ``deadline``
        waits for may be among them. True at most ``backlog_grace`` s past the deadline."""
        return self.undecoded_by(self.core.undelivered_since(vs.vehicle), deadline, now)

    def undecoded_by(self, oldest: float | None, deadline: float, now: float) -> bool:
        """The frame that arrived at ``oldest`` (clock s; None: none waits), not decoded yet,
        came before ``deadline``, and ``now`` is at most ``backlog_grace`` s past it."""
        return oldest is not None and oldest <= deadline and now - deadline <= self.core.config.backlog_grace

    def drained_to_handback(self, vs: VehicleState, now: float) -> bool:
        """Every frame of ``vs`` that arrived before its operator handed it back (live,
        :attr:`VehicleState.handback_at`) has been taken: none waits undecoded on its link's
        thread nor in the worker's queue (:attr:`ServiceCore.untaken_since`), so its newest telemetry
        sample is where it was then, or since. A resume waits for those frames only so long
        (worker.CommandOrder) and the vehicle, GUIDED and armed, is ready at once: its samples
        at rest may still wait behind it, and its first move is offset from the newest sample
        (:meth:`ServiceCore._choose`). True when nothing is awaited, and at most ``backlog_grace`` s past
        the hand-back (as the service's own backlog, :meth:`undecoded_by`)."""
        return vs.handback_at is None or not self.undecoded_by(self.core.untaken_since(vs.vehicle), vs.handback_at,
                                                                now)
