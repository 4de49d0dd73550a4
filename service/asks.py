"""Which vehicles the service may ask for something that changes nothing on them (the one idea here).

A request for a vehicle's origin, its telemetry rate or its failsafe's parameters only asks
it to send a message; it goes only to a vehicle whose link is configuring, ready or connected
and that is the service's, never to one an operator took over, nor a rebooted one
(:meth:`VehicleAsks.may_ask`). Each tick hands the ones it may ask to the part that asks
(:class:`~robustloc.service.origins.OriginWatch`,
:class:`~robustloc.service.telemetry_rates.TelemetryRates`,
:class:`~robustloc.service.failsafe_watch.FailsafeWatch`). :class:`VehicleAsks` is the part of
:class:`~robustloc.service.vehicles.VehicleControl` that does it; it keeps no state of its own.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from robustloc.service.states import Control, Link

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState


class VehicleAsks:
    """The requests of a service's tick (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its config, vehicles and parts)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    @staticmethod
    def may_ask(vs: VehicleState, failsafe_read: bool = False) -> bool:
        """A request that changes nothing on the vehicle (for its origin, a telemetry rate, a
        read of its failsafe's parameters) may go to ``vs``: its link is configuring, ready
        or connected and it is the service's (never one an operator took over); and, but for
        a failsafe read (``failsafe_read``: the parameters decide whose it is), its clock was
        seen to go on and it is not one that may be its operator's
        (:attr:`FailsafeFacts.wait`). Never a rebooted one."""
        if vs.link not in (Link.CONFIGURING, Link.READY, Link.CONNECTED) or vs.control != Control.SERVICE:
            return False
        return failsafe_read or (vs.failsafe.wait is None and vs.clock_checked)

    def origins(self, now: float) -> None:
        """Request each vehicle's GPS_GLOBAL_ORIGIN (:meth:`OriginWatch.ask`) that the service
        may ask (:meth:`may_ask`; a rebooted one's new origin would be ignored). In any mission
        state (idle before a start too: a view maps through the origin before the first plan):
        the request only asks the vehicle to send a message, it changes nothing on it."""
        for vs in self._core.vehicles.values():
            if self.may_ask(vs):
                self._core.origin_watch.ask(vs, now)

    def failsafe_params(self, now: float) -> None:
        """With ``auto_resume_after_own_failsafe``, read each vehicle's failsafe parameters
        (:meth:`FailsafeWatch.ask_params`). A read changes nothing on the vehicle; it goes
        only to one whose link is configuring, ready or connected and that is the service's
        (also while its failsafe's words are awaited: they decide whose it is), never to one
        an operator took over."""
        if not self._core.config.auto_resume_after_own_failsafe:
            return
        for vs in self._core.vehicles.values():
            if self.may_ask(vs, failsafe_read=True):
                self._core.failsafe_watch.ask_params(vs, now)

    def telemetry_rates(self, now: float) -> None:
        """Ask each vehicle for the telemetry the service reads at ``telemetry_rate_hz``
        (:meth:`TelemetryRates.ask`): of a vehicle whose link is configuring, ready or
        connected, whose clock was seen to go on, and that is the service's (never of one an
        operator took over, nor while it may be its operator's:
        :attr:`FailsafeFacts.wait`)."""
        if self._core.config.telemetry_rate_hz <= 0:
            return
        for vs in self._core.vehicles.values():
            if self.may_ask(vs):
                self._core.telemetry_rates.ask(vs, now)
