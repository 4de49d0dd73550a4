"""Whether a vehicle rebooted, as its clock shows it (the one idea here: a clock that went back or restarted).

A telemetry sample behind the vehicle's newest is reordered, re-delivered, or its clock
restarted: only samples that keep coming behind for REBOOT_CONFIRM s of their arrivals (and
REBOOT_SAMPLES of them) are a reboot (:meth:`RebootWatch.clock_back`), or a live sample whose
clock lags the vehicle's clock carried on from its newest (:func:`clock_restarted`). A change
that looked like a boot (disarmed, out of GUIDED, after a silence) is judged by the clock too:
not a reboot, it is its operator's (:meth:`RebootWatch.judge_boot_like`). A rebooted vehicle
leaves the mission, never commanded again (:meth:`RebootWatch.rebooted`). :class:`RebootWatch`
is the part of :class:`~robustloc.service.vehicles.VehicleControl` that does it; its state per
vehicle is on ``VehicleState`` (``back_since``, ``back_count``, ``boot_like``, ``interleaved``,
``two_clocks_wall``).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

from robustloc.service.own_changes import link_fact
from robustloc.service.states import Link, Mission, Phase

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")

REBOOT_CONFIRM = 2.0    # s wall of telemetry only behind the newest sample before it counts as a reboot
REBOOT_SAMPLES = 3      # ... and at least this many samples (a re-delivered burst is neither)
#: s a live sample in order, after a boot-like heartbeat or samples behind the newest, may lag
#: the vehicle's clock carried on from the newest sample by the arrivals between them before its
#: clock restarted (a reboot after an uptime shorter than its boot plus REBOOT_CONFIRM: its new
#: clock overtakes the newest sample before the reboot is confirmed); a vehicle up less than
#: this before its reboot cannot be told from a live stream's delay (then the human wins)
REBOOT_LAG = 1.0
#: s wall a change that looks like a boot (disarmed, out of GUIDED) waits for a telemetry sample
#: to tell a reboot from a ground station's (or two of the vehicle's telemetry periods if longer)
BOOT_LIKE_WAIT = 1.0
#: s without a heartbeat before one that can be an autopilot's first after its boot (it sends
#: nothing while it boots; heartbeats come at 1 Hz)
BOOT_SILENCE = 1.5
#: telemetry that falls behind its newest sample and then goes on in order this many times within
#: TWO_CLOCKS_WINDOW s of wall time comes from two clocks on one vehicle key: two autopilots with
#: one SYSID_THISMAV (a live stream is never reordered so; a re-delivered burst falls behind once)
TWO_CLOCKS_TIMES = 3
TWO_CLOCKS_WINDOW = 10.0


def clock_restarted(vs: VehicleState, t: float, arrived: float) -> bool:
    """A live sample at ``t`` (in order, arrived at ``arrived``), the first after a
    boot-like heartbeat (:attr:`VehicleState.boot_like`) or after samples behind the
    newest, whose clock lags the vehicle's clock carried on from the newest sample (by the
    arrivals between them) by REBOOT_LAG s or more: its clock restarted, and its new clock
    overtook the newest sample before REBOOT_CONFIRM s of samples behind it confirmed the
    reboot (:meth:`RebootWatch.clock_back`). A live stream's clock keeps pace with its
    arrivals; an outage's recovered frames come late (``catching_up``), and are not judged so.
    Called on every telemetry sample: a plain function of the vehicle's state."""
    if vs.newest_arrived is None or vs.catching_up or not vs.telemetry \
            or (vs.boot_like is None and vs.back_since is None):
        return False
    return vs.newest_time + (arrived - vs.newest_arrived) - t >= REBOOT_LAG


class RebootWatch:
    """The reboot judgement of a service (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its vehicles, mission,
    journal, counters, refusals, takeover and step budget)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def judge_boot_like(self, vs: VehicleState, now: float | None = None) -> None:
        """Judge a change that looked like a boot (:attr:`VehicleState.boot_like`): with
        ``now`` (a tick), only once BOOT_LIKE_WAIT s (or two telemetry periods) passed with no
        telemetry sample at all since (none behind its newest either: that is a reboot being
        confirmed, :meth:`clock_back`); without, at once (a sample in order came: its clock went
        on). Not a reboot, the change is its operator's, as any the service did not make."""
        reason, wall, since = vs.boot_like
        if now is not None and (vs.back_since is not None or self._core.waits.waited(wall, now) <= max(
                BOOT_LIKE_WAIT, 2.0 * vs.telemetry_period())):
            return
        vs.boot_like = None
        if vs.link != Link.REBOOTED:
            self._core.handover.take(vs, reason, since=since)   # taken at the heartbeat that showed it

    def went_on_after_falling_behind(self, vs: VehicleState, now: float) -> None:
        """Its telemetry is in order again after samples behind the newest (the sample that
        shows it arrived at ``now``). Again and again (TWO_CLOCKS_TIMES within TWO_CLOCKS_WINDOW
        s of their arrivals) it is two clocks on one key: a second
        autopilot with the same SYSID_THISMAV, whose heartbeats (MANUAL, disarmed) also pause
        the vehicle by its operator. Health names it while it lasts (warned and counted once
        an episode)."""
        vs.interleaved.append(now)
        if len(vs.interleaved) < TWO_CLOCKS_TIMES or now - vs.interleaved[0] > TWO_CLOCKS_WINDOW:
            return
        if vs.two_clocks_wall is None or now - vs.two_clocks_wall > TWO_CLOCKS_WINDOW:
            self._core.counters["vehicle.two_clocks"] += 1
            log.warning("vehicle %d: its telemetry comes on two clocks: two autopilots with SYSID_THISMAV %d?",
                        vs.vehicle, vs.vehicle)
        vs.two_clocks_wall = now

    def clock_back(self, vs: VehicleState, t: float, now: float, arrived: float) -> None:
        """A telemetry sample behind the newest: reordered, re-delivered (a burst, after a
        restart), or the vehicle's clock restarted. Only samples that keep coming behind for
        REBOOT_CONFIRM s of their arrivals (and REBOOT_SAMPLES of them, none in order between:
        a live stream is never that far out of order) are a reboot: then the vehicle's
        clock, and with it its poses and bearings, can no longer be tied to its track, and
        after a reboot an autopilot may also have a new local origin. The vehicle leaves the
        mission (:meth:`rebooted`)."""
        if vs.back_since is None:
            vs.back_since, vs.back_count = arrived, 0
        vs.back_count += 1
        if vs.back_count >= REBOOT_SAMPLES and arrived - vs.back_since >= REBOOT_CONFIRM:
            self.rebooted(vs, t, now)

    def rebooted(self, vs: VehicleState, t: float, now: float, how: str | None = None) -> None:
        """Take a rebooted vehicle out: never commanded again (not even to GUIDED and armed,
        which a heartbeat after the reboot would otherwise start), its bearings refused,
        reported (``link`` rebooted, ``vehicle.rebooted``, health degraded). The mission goes
        on with the others; with none left it stops. ``how``: how its clock showed it (None:
        it went back from the newest sample to ``t``)."""
        core = self._core
        newest = vs.newest_time
        # the journal's, serve's line's and the refusal's words of it
        said = f"telemetry at {t:.3f} s after {newest:.3f} s" if how is None else how
        refused = f"its clock went back from {newest:.1f} s to {t:.1f} s" if how is None else how
        how = f"its clock went back from {newest:.3f} s to {t:.3f} s" if how is None else how
        # journaled (with the mission's stop it causes, in one transaction) before anything
        # changes: a restart keeps it out
        fact = ("control", vs.vehicle, link_fact(vs, "rebooted", how))
        stops = core.mission in (Mission.RUNNING, Mission.PAUSED) and all(
            o is vs or o.phase == Phase.OUT for o in core.vehicles.values())

        def out() -> None:
            # the one line an operator reads of it: what it means and what to do, which a
            # pause's line said just before (its boot's heartbeat) would otherwise contradict
            log.warning("vehicle %d rebooted: %s; out of the mission%s, never commanded again (a resume is "
                        "refused): start serve on a new --journal to drive it",
                        vs.vehicle, said, " (every vehicle rebooted: the mission stopped)" if stops else "")
            core.counters["vehicle.rebooted"] += 1
            vs.phase, vs.journaled_link = Phase.OUT, "rebooted"
            vs.link, vs.target, vs.arrival_time = Link.REBOOTED, None, None
            vs.boot_like = None   # its boot's MANUAL (or INITIAL_MODE), disarmed: no operator's
            for b in [h for _w, h in vs.held] + [s for s, _unix in vs.suspect]:
                core.reject("bearing", f"vehicle {vs.vehicle} rebooted: bearing at {b.time:.3f} s not used",
                            publish=False)
            vs.held, vs.suspect = [], []
            core.reject("vehicle", f"vehicle {vs.vehicle} rebooted ({refused}): out of the mission, no longer commanded")

        if stops:
            core._set_mission(Mission.STOPPED, "every vehicle rebooted", also=[fact], then=out)
            return
        core.journal.append_many([fact])
        out()
        if core.mission in (Mission.RUNNING, Mission.PAUSED):
            core.step_budget.check_completion()
