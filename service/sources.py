"""Which MAVLink messages on a vehicle's key are its autopilot's.

A vehicle's key (``<prefix>/<vehicle>/mavlink/out``) may carry frames of other systems (a
vehicle with another SYSID_THISMAV, a bridge's mix-up), of other components on its system (a
companion computer, a gimbal, a camera, a second autopilot) and heartbeats of an autopilot
that is no ArduPilot Rover (PX4, a Copter): none of them is taken as the vehicle's state, each
is counted and named once (``service/state``: ``other_systems``, ``other_components``,
``other_autopilots``, ``not_rover``). :class:`SourceFilter` is the part of
:class:`~robustloc.service.vehicles.VehicleControl` that tells them apart.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from robustloc.bridges import autopilot

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: other system ids (and components) remembered per vehicle key (a vehicle with another
#: SYSID_THISMAV, a bridge's mix-up)
MAX_OTHER_SYSTEMS = 8


class SourceFilter:
    """The source check of a service's MAVLink input (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its config, counters and
    refusals)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def takes(self, vs: VehicleState, msg: Any) -> bool:
        """``msg``, on the key of ``vs``, is its autopilot's, to be taken: of its system id, of
        its ``autopilot_component`` (:func:`autopilot.from_autopilot`) and, a heartbeat, an
        ArduPilot Rover's (:func:`autopilot.not_rover`). Any other is counted and named."""
        core = self._core
        if msg.get_srcSystem() != vs.vehicle:
            core.counters["mavlink.wrong_system"] += 1
            if len(vs.other_systems) < MAX_OTHER_SYSTEMS:   # shown while the service waits for it
                vs.other_systems.add(msg.get_srcSystem())
            return False
        if not autopilot.from_autopilot(msg, vs.vehicle, core.config.autopilot_component):
            self._other_component(vs, msg)
            return False
        if msg.get_type() == "HEARTBEAT":
            why = autopilot.not_rover(msg)
            if why is not None:
                self._not_rover(vs, why)
                return False
            vs.not_rover = None
        return True

    def _not_rover(self, vs: VehicleState, why: str) -> None:
        """Its autopilot's heartbeat is none of an ArduPilot Rover's (:func:`autopilot.not_rover`:
        PX4, a Copter or a Plane): the service would read its mode wrong and
        command another mode than it means (its GUIDED, 15, is a Copter's AUTOTUNE), so the
        heartbeat is not taken (nor counted as heard: a vehicle that sends only such is never
        commanded, and one that was is lost). Counted (``mavlink.not_rover``), refused on
        diagnostics once a reason, named by health (:attr:`VehicleState.not_rover`)."""
        core = self._core
        core.counters["mavlink.not_rover"] += 1
        if vs.not_rover != why:
            vs.not_rover = why
            core.reject("mavlink", f"vehicle {vs.vehicle}: its autopilot's HEARTBEAT says {why}: the service reads "
                                   "and commands ArduPilot Rover's modes (GUIDED = 15), so it is not taken and "
                                   "nothing is sent to it")

    def _other_component(self, vs: VehicleState, msg: Any) -> None:
        """A message on the vehicle's system id that is not its autopilot's
        (:func:`autopilot.from_autopilot`: a companion computer, a gimbal, a camera, a ground
        station or a second autopilot on another component, each with a clock, a position
        and a mode of its own; or a heartbeat of the autopilot's component that says it is no
        autopilot): nothing of the vehicle's state is taken from it. Counted
        (``mavlink.other_component``); the first of each component is refused with its
        reason on diagnostics, and the component shown in ``service/state``
        (``other_components``); a component whose heartbeat says it is an autopilot's, once
        more, with the ``autopilot_component`` that would make it the vehicle's
        (``other_autopilots``)."""
        core = self._core
        core.counters["mavlink.other_component"] += 1
        comp, ours = msg.get_srcComponent(), core.config.autopilot_component
        if comp != ours and msg.get_type() == "HEARTBEAT" and autopilot.says_autopilot(msg) \
                and comp not in vs.other_autopilots and len(vs.other_autopilots) < MAX_OTHER_SYSTEMS:
            # an autopilot on another component: a PX4 whose MAV_COMP_ID is not the configured
            # one, or a second autopilot, or a companion that claims to be one: said once, with
            # the setting that makes it the vehicle's if it is (never taken on its word)
            vs.other_autopilots.add(comp)
            if len(vs.other_components) < MAX_OTHER_SYSTEMS:
                vs.other_components.add(comp)
            core.reject("mavlink", f"vehicle {vs.vehicle}: a HEARTBEAT of an autopilot (type {msg.type}, autopilot "
                                   f"{msg.autopilot}) on component {comp}, not autopilot_component {ours}: not taken "
                                   f"as the vehicle's; if it is its autopilot, set autopilot_component = {comp}")
            return
        if comp in vs.other_components or len(vs.other_components) >= MAX_OTHER_SYSTEMS:
            return
        vs.other_components.add(comp)
        if comp == ours:
            why = (f"a HEARTBEAT of component {comp} that is no autopilot's (type {msg.type}, autopilot "
                   f"{msg.autopilot}): not taken as the vehicle's")
        else:
            why = (f"{msg.get_type()} of component {comp}, not its autopilot's ({ours}): "
                   "that component's messages are not taken as the vehicle's state")
        core.reject("mavlink", f"vehicle {vs.vehicle}: {why}")
