"""Vehicles: the link and mission state machines, per vehicle (ArduPilot Rover conventions).

Link (:class:`Link`)::

    waiting (no heartbeat) -> configuring (DO_SET_MODE GUIDED, ARM, retried until the
    heartbeat shows GUIDED + armed) -> ready
    ready -> configuring (the vehicle left GUIDED/armed) ; any -> lost (no heartbeat for
    heartbeat_timeout: stop commanding) -> configuring (heartbeat back; resend the target)
    any -> rebooted (its clock went back: out of the mission, never commanded again)
    heard in a completed mission -> connected (not GUIDED and armed; the service sets it up
    no more) or ready (GUIDED and armed), as its heartbeat shows

Step of a vehicle (:class:`Phase`)::

    idle -> [a first bearing of its own, or bearing_timeout] -> moving
    (SET_POSITION_TARGET_LOCAL_NED, type_mask 3580) -> awaiting-bearing (arrived within
    tolerance) -> completing (its bearing is staged) -> idle (the update took it; plan the
    next step) ... -> done (step or covariance budget met); out (rebooted)
    idle -> no-bearings (``max_moves_without_bearing`` moves made without a new bearing of
    its own: held, HOLD commanded) -> idle (a bearing of its own came, or a resume: GUIDED
    again, planned)

Control (:class:`Control`): the ground station always wins. A mode change, disarm or
failsafe of a ready vehicle that the service did not command puts that vehicle in
``paused-by-operator`` at once (one that looks like a boot, disarmed out of GUIDED after a
silence, once its clock shows it was no reboot, :attr:`VehicleState.boot_like`; nothing is
sent meanwhile): journaled, counted, shown on ``service/mission`` and ``service/health``;
from then on the service sends it nothing (no mode, no arm, no
target) until ``{"command": "resume", "vehicle": N}``, and what the operator does with it is
no step of the service's: no arrival is seen, a bearing taken meanwhile is kept as any
bearing but completes no step, and the resume gives up the step it was on and plans the
next from where the vehicle is (:meth:`VehicleState.handed_back`). The one configured exception,
``auto_resume_after_own_failsafe``, applies only to a failsafe's mode (FAILSAFE_MODES, still
armed) seen when the service's link to the vehicle comes back (its heartbeat was lost, or
the service restarted), and only when the vehicle's own words say it was its GCS failsafe
(Rover's "GCS Failsafe" or "GCS Failsafe Cleared", GCS_FAILSAFE_TEXTS) and no other ground
station was heard driving it around the outage (:func:`failsafe_watch.failsafe_evidence`): a
station's HOLD made while the service heard nothing looks the same on the wire. Until the
words come (at most ``heartbeat_timeout`` s of arrivals) nothing is sent; without them the
human wins (:attr:`FailsafeFacts.wait`). One failsafe is taken back once: a failsafe's
mode seen after that, in the window or not, is a new change (:attr:`FailsafeFacts.taken`). Across
a restart the same rule holds: what the service left each vehicle in (ready, its own
change, a reboot) is journaled as a ``control`` event with a ``link`` field, and the first
heartbeat after the restart is judged against it (:attr:`VehicleState.left_as`); a takeover
is journaled with when it was taken and the step's arrival (:meth:`VehicleState.takeover_fact`),
so a vehicle its operator had is restored on the same step, as live. A vehicle
armed in another mode than GUIDED when first heard, with no such journaled state, is its
operator's too. A mode or arming
change the service commanded itself (HOLD at a stop, a hold for want of bearings) is
expected until a heartbeat shows it (:attr:`VehicleState.own_change`): it is never taken
for an operator's, and until it shows, a heartbeat from before it does not make the
vehicle ready.

Mission (:class:`Mission`): idle -> running <-> paused; -> stopped -> running (start,
resume; refused when every vehicle rebooted); -> completed (terminal). Every
mission transition is journaled with its cause (:meth:`VehicleControl._set_mission`);
on completed and stopped, and on shutdown while running, each vehicle the service
controls gets the ``on_complete`` action (hold, disarm, rtl or none).

The states are :mod:`robustloc.service.states`; the parts of :class:`VehicleControl` beside
the state machines are each a module of its own, named in the class's docstring.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges import autopilot
from robustloc.bridges.autopilot import (
    GUIDED,
    Arm,
    Attitude,
    CommandAck,
    GlobalOrigin,
    Heartbeat,
    LocalPosition,
    MissionAck,
    MissionRequest,
    ReportedTarget,
    SetMode,
    TAKEOVER_ACKS,
    StatusText,
    SystemTime,
)
from robustloc.graphs.archive import HOT_ROWS, Rows
from robustloc.scenario_files import float32_problem
from robustloc.service.asks import VehicleAsks
from robustloc.service.budgets import StepBudget
from robustloc.service.failsafe_watch import FailsafeFacts, FailsafeWatch
from robustloc.service.handover import Handover
from robustloc.service.origins import OriginRequests, OriginWatch
from robustloc.service.own_changes import OwnChanges, judged_against, link_fact, shows_uncommanded
from robustloc.service.reboots import BOOT_SILENCE, TWO_CLOCKS_TIMES, RebootWatch, clock_restarted
from robustloc.service.sources import SourceFilter
from robustloc.service.states import Control, Link, Mission, Phase
from robustloc.service.target_reports import DestinationWatch, TargetReports
from robustloc.service.telemetry_rates import RateRequests, TelemetryRates, median_gap

log = logging.getLogger(__name__)

M = mavlink2
DUPLICATE_MEMORY = 8_192  # accepted-bearing keys kept per vehicle for the duplicate check
MAX_COORDINATE = 1e7    # m: |x|, |y| of LOCAL_POSITION_NED beyond this are implausible (Earth ~6.4e6 m)
MAX_TELEMETRY_JUMP = 3600.0  # s a telemetry sample may lead the previous one (while the link is up)
#: s an ATTITUDE's time may lag the newest position before it counts as a sample behind it (the
#: two messages are sent apart; a reboot restarts the clock from 0)
ATTITUDE_CLOCK_BACK = 1.0
#: s of wall time health names bearings of a vehicle lost in transit (beyond its sensor's cache),
#: or refused for a time in a gap of its telemetry (its frames lost on the way)
MISSED_WINDOW = 60.0
#: GUIDED / arm commands (one per ``command_retry``) a vehicle may take without becoming
#: ready before health says so (``vehicles_not_ready``): its pre-arm checks fail, or it
#: ignores the commands
NOT_READY_COMMANDS = 5
#: s of the vehicle's clock a first position waits for an ATTITUDE (the start pose's heading)
#: before the vehicle is registered at heading 0 (counted: ``vehicle.no_attitude``)
ATTITUDE_GRACE = 2.0
#: s of the service's clock it waits when the vehicle's telemetry stops after its first
#: position (a vehicle waiting for a target); longer than ATTITUDE_GRACE, so that input held
#: up on the way (a stalled link, then a burst) is not taken for a missing ATTITUDE
ATTITUDE_WALL_GRACE = 10.0


def bearing_key(sensor: str, seq: int, time: float, azimuth: float) -> tuple:
    """A bearing's identity for the duplicate check: (sensor, seq, time); a sensor that
    does not number its bearings (seq 0) is told apart by its azimuth as well."""
    return (sensor, seq, time) if seq else (sensor, 0, time, azimuth)


def interpolation_error(max_acceleration: float, since: float, until: float) -> float:
    """m: the farthest a vehicle whose acceleration (speeding up, braking or turning) never
    exceeds ``max_acceleration`` m/s² can be from the point interpolated linearly between
    two of its known positions, ``since`` s after the first and ``until`` s before the
    second: ``a * since * until / 2`` (linear interpolation's error, |p(t) - L(t)| <=
    (t - t0)(t1 - t)/2 * max|p''|; a T²/8 in the middle of a gap of T s), whatever its
    speed. Infinite when no bound is set (``max_acceleration`` 0)."""
    if max_acceleration <= 0:
        return math.inf
    return 0.5 * max_acceleration * max(since, 0.0) * max(until, 0.0)


@dataclass
class VehicleState:
    vehicle: int
    link: Link = Link.WAITING
    phase: Phase = Phase.IDLE
    control: Control = Control.SERVICE
    control_reason: str = ""
    #: vehicle clock s of its newest sample when its operator took it (journaled with the takeover,
    #: restored by a restart; None: the service's, or taken in an older version's journal without
    #: it): a bearing taken by then can still complete the service's step
    operator_since: float | None = None
    hb_wall: float | None = None     # clock s the worker took its autopilot's last heartbeat
    #: clock s that heartbeat arrived (the transport's stamp; when it was taken where nothing stamps it)
    hb_heard: float | None = None
    #: the arrival (the transport's stamp) of the last heartbeat before its link was judged lost
    lost_heard: float | None = None
    mode: int | None = None
    armed: bool = False
    last_command_wall: float = -math.inf
    #: GUIDED / arm commands sent since the vehicle was last ready (health: NOT_READY_COMMANDS)
    configure_commands: int = 0
    #: commands it acks (autopilot.ACKED_COMMANDS: mode, arm, requests) the service sent since
    #: it last acked one of the service's: an autopilot that signs drops unsigned ones unanswered
    commands_unanswered: int = 0
    status_text: str = ""   # the autopilot's latest STATUSTEXT (at most 50 characters)
    telemetry: deque = field(default_factory=lambda: deque(maxlen=4096))   # (t s, x, y)
    #: (t s, x, y) where the vehicle was before its first live telemetry sample, just after a
    #: restart of ours, oldest first: its newest journaled pose and planning sample; () not restarted
    anchors: tuple = ()
    #: (the newest telemetry sample it was computed at, telemetry_period()): a cache
    _period: tuple = (None, 0.0)
    yaw: float = 0.0
    attitude_seen: bool = False   # an ATTITUDE with a valid yaw has come (the start pose waits for it)
    first_position: tuple[float, float, float] | None = None   # (t, x, y) of the first position: the start pose
    first_position_wall: float = math.inf   # service clock s when it came
    registered: bool = False
    pose_times: Rows | None = None   # vehicle clock s of each pose (8 bytes a pose)
    first_pose_time: float = -math.inf   # pose_times[0], kept: once spilled it is a read of the file
    belief: tuple[float, float] | None = None   # believed (x, y) of the latest pose (the journal's
    #   odometry events hold every earlier one)
    target: tuple[float, float] | None = None
    heading: float | None = None
    target_wall: float = 0.0
    resends: int = 0
    arrival_time: float | None = None
    arrival_wall: float = 0.0
    ready_wall: float = 0.0          # wall when the link last became ready
    commanded: bool = False          # the service has had it ready (GUIDED, armed) since it started
    #: clock s the heartbeat that last brought it back after a loss (or a restart of ours)
    #: arrived (the transport's stamp): its own failsafe's window counts from there
    back_wall: float | None = None
    back_after_restart: bool = False  # ... and that was the service's restart, not a lost link
    #: the journal's last link fact of it before this start is its loss (``lost``), with no
    #: ``ready``, own change, takeover or hand-back after it (each shows the link up again, or
    #: a hand-back while lost journals its own loss): the outage began before the restart, and
    #: what was heard of it then (a station driving it, its words) is not in the journal, so
    #: its failsafe is not taken back
    lost_at_restart: bool = False
    #: (mode, armed) the journal says the service last left the vehicle in (GUIDED, armed once
    #: it was ready), set by a restart and judged against by its first heartbeat; None when the
    #: journal shows no such state (never configured, or an operator's since)
    left_as: tuple[int, bool] | None = None
    #: ... and that is the mode and arming heard before a journaled loss of its link, not a
    #: state the service left it in (handed back, or first heard, and not yet ready): the same
    #: state found again is judged as when first heard (armed in a pilot's mode: its operator's)
    left_heard: bool = False
    journaled_link: str | None = None  # the last link fact journaled of it: ready, own-change, lost, rebooted
    unix_offset: float | None = None  # s: Unix time - boot time, from its SYSTEM_TIME
    origin: tuple[float, float, float] | None = None   # its EKF origin (lat deg, lon deg, alt m), GPS_GLOBAL_ORIGIN
    origin_asks: OriginRequests = field(default_factory=OriginRequests)   # (:class:`~robustloc.service.origins.OriginWatch`)
    #: its telemetry-rate requests (:class:`~robustloc.service.telemetry_rates.TelemetryRates`)
    rates: RateRequests = field(default_factory=RateRequests)
    unmapped: list = field(default_factory=list)   # Unix-stamped Bearings before the first SYSTEM_TIME
    bearings_used: int = 0           # its bearings the estimator took (its first look is one)
    bearings_refused: int = 0        # its bearings refused since it last had one accepted
    position_refused: str | None = None   # why its last LOCAL_POSITION_NED was refused (float32 reach)
    bearing_refusal: str = ""        # the reason of the last of them
    blind_moves: int = 0             # moves planned in a row without a new bearing of its own
    bearings_at_plan: int = 0        # bearings_used when it was last planned
    #: a mode or arming change the service commanded and no heartbeat has shown yet:
    #: (mode or None, armed or None, wall s it was sent)
    own_change: tuple[int | None, bool | None, float] | None = None
    #: the service has asked for GUIDED (SET_MODE) since a heartbeat last showed it: a change
    #: into GUIDED is then its own, and otherwise someone else's (as any other mode's)
    guided_asked: bool = False
    #: the targets the service sent it and the destinations it reported, the report gate
    #: (:class:`~robustloc.service.target_reports.DestinationWatch`)
    reports: TargetReports = field(default_factory=TargetReports)
    #: clock s the newest message of its autopilot the service took arrived (the transport's stamp)
    arrived_last: float = -math.inf
    #: s: the longest its autopilot was quiet (no message of it arrived) since its last
    #: heartbeat, to the message being taken: a silence of every message, not one heartbeat
    #: lost beside its telemetry, may be a boot
    quiet_longest: float = 0.0
    steps: int = 0
    last_bearing_time: float = -math.inf
    held: list = field(default_factory=list)        # (wall, Bearing) waiting for telemetry
    plan_time: float | None = None   # vehicle time of a target restored from the journal
    #: (Bearing, its Unix stamp as sent or None) received before the first position (the stamp: for
    #: the wording of a refusal, BearingIntake._check_bearing)
    early: list = field(default_factory=list)
    #: a resume left for later (VehicleControl._retry_withheld): a restored target before live
    #: telemetry, one the report gate holds back, or the first plan after a hand-back waiting
    #: for the frames that arrived before it (:attr:`handback_at`)
    resume_pending: bool = False
    #: clock s its operator handed it back (live: :meth:`Handover.release`): its
    #: first plan waits for the frames of it that arrived before then to be taken
    #: (:meth:`InputWaits.drained_to_handback`); None: nothing to wait for (planned since, or restored)
    handback_at: float | None = None
    back_since: float | None = None  # arrival (clock s) of the first of the samples on a restarted clock
    #: a change the service did not make that looks like a boot (disarmed, out of GUIDED, in a
    #: heartbeat after BOOT_SILENCE s without one or with its telemetry behind its newest):
    #: (the reason it is its operator's if it is not a reboot, wall s, vehicle clock s of its
    #: newest sample then: when its operator took it, if so); judged by its clock
    #: (:meth:`~robustloc.service.reboots.RebootWatch.judge_boot_like`)
    boot_like: tuple[str, float, float] | None = None
    #: (system, clock s) of the last other ground station heard driving it: a command on its
    #: key, or the vehicle's accepted answer to one (also while its link is lost)
    station_heard: tuple[int, float] | None = None
    #: what it said of its failsafes, and its failsafe's parameters
    #: (:class:`~robustloc.service.failsafe_watch.FailsafeWatch`)
    failsafe: FailsafeFacts = field(default_factory=FailsafeFacts)
    clock_checked: bool = True       # False: no command until a telemetry sample shows the clock went on
    back_count: int = 0
    #: arrival (clock s) of the newest live telemetry sample (None: none in this process)
    newest_arrived: float | None = None
    #: arrivals (clock s) of the last times its telemetry went on in order after falling behind (TWO_CLOCKS_TIMES)
    interleaved: deque = field(default_factory=lambda: deque(maxlen=TWO_CLOCKS_TIMES))
    two_clocks_wall: float | None = None   # wall s its telemetry was last seen on two clocks
    bearings_missed: int = 0          # its bearings lost in transit that its sensor's cache no longer held
    missed_wall: float | None = None  # wall s the last of them was found missing
    gap_bearings: int = 0             # its bearings refused for a time in a gap of its telemetry
    gap_wall: float | None = None     # wall s the last of them was refused
    catching_up: bool = False         # its newest frame came late (one of an outage's, recovered or queued)
    suspect: list = field(default_factory=list)   # (Bearing, Unix stamp) that came while the telemetry was behind
    accepted: dict = field(default_factory=dict)    # hash(bearing_key) -> (time, azimuth)
    other_systems: set = field(default_factory=set)  # other system ids that sent frames on its key
    #: components on its system id that are not its autopilot (SourceFilter._other_component)
    other_components: set = field(default_factory=set)
    #: of those, the components whose heartbeat says it is an autopilot's (not the configured
    #: ``autopilot_component``: a PX4 with another MAV_COMP_ID, a second autopilot, a spoof)
    other_autopilots: set = field(default_factory=set)
    #: why its autopilot's last heartbeat was none of an ArduPilot Rover's (autopilot.not_rover), None: it was
    not_rover: str | None = None
    _prune_at: int = 4096
    #   (pruned to the reorder window: anything older is refused as out of order anyway)
    #: (x, y) believed at each of its newest HOT_ROWS poses, oldest first (the journal's
    #: odometry events hold every one): where a late bearing goes (:meth:`pose_near`)
    pose_beliefs: deque = field(default_factory=lambda: deque(maxlen=HOT_ROWS))

    def start_poses(self, t: float, belief, store=None) -> None:
        """The first pose: at vehicle time ``t`` s, believed at ``belief`` (x, y); ``store``:
        where the older pose times go (:class:`Rows`)."""
        self.pose_times, self.belief = Rows(np.array(float(t)), store), (float(belief[0]), float(belief[1]))
        self.first_pose_time = float(t)
        self.pose_beliefs.clear()
        self.pose_beliefs.append(self.belief)

    def add_pose(self, t: float, belief) -> None:
        """A new pose (an odometry step) at vehicle time ``t`` s, believed at ``belief``."""
        self.pose_times.append(float(t))
        self.belief = (float(belief[0]), float(belief[1]))
        self.pose_beliefs.append(self.belief)

    def pose_near(self, t: float) -> tuple[int, tuple[float, float] | None]:
        """The pose nearest vehicle time ``t`` (the one at or before it, :meth:`pose_at`, or the
        next) and its believed (x, y) (None for one older than the newest HOT_ROWS)."""
        k = self.pose_at(t)
        if k + 1 < len(self.pose_times) and self.pose_times[k + 1] - t < t - self.pose_times[k]:
            k += 1
        return k, self.pose_belief(k)

    def pose_belief(self, k: int) -> tuple[float, float] | None:
        """Believed (x, y) of pose ``k`` (None for one older than the newest HOT_ROWS, or none)."""
        n = 0 if self.pose_times is None else len(self.pose_times)
        old = n - len(self.pose_beliefs)
        return self.pose_beliefs[k - old] if old <= k < n else None

    def moved_since_pose(self, k: int, least: float) -> tuple[float, float] | None:
        """(dx, dy) m from pose ``k``'s belief to the newest telemetry sample: how far its own
        odometry says the vehicle drove since that pose (an operator's drive, a move whose
        bearing never came); None when no farther than ``least`` m (it is at that pose), or
        without telemetry or that pose's belief."""
        at = self.pose_belief(k)
        if at is None or not self.telemetry:
            return None
        d = (self.telemetry[-1][1] - at[0], self.telemetry[-1][2] - at[1])
        return d if math.hypot(*d) > least else None

    def pose_at(self, t: float) -> int:
        """Index of the newest pose at or before vehicle time ``t`` (1 ns; 0 before the first).
        The times are sorted, so a time within the newest HOT_ROWS poses (every bearing the
        reorder window admits) is looked up there alone."""
        times = self.pose_times
        lo = max(len(times) - HOT_ROWS, 0)
        tail = times[lo:]
        if lo and t + 1e-9 < tail[0]:
            lo, tail = 0, times.array
        return max(lo + int(np.searchsorted(tail, t + 1e-9, side="right")) - 1, 0)

    def remember(self, key: tuple, azimuth: float, t: float, window: float) -> None:
        """Record an accepted bearing's key ``(sensor, seq, time)`` and azimuth for the
        duplicate check; forget those older than the reorder window (refused as out of
        order anyway) and, past DUPLICATE_MEMORY keys, the oldest (8x the 1 024 samples a
        publisher's cache can re-deliver), so memory stays bounded at any bearing rate."""
        self.accepted[hash(key)] = (t, azimuth)
        if len(self.accepted) > DUPLICATE_MEMORY:
            del self.accepted[next(iter(self.accepted))]
        if len(self.accepted) > self._prune_at:
            horizon = max(self.last_bearing_time, t) - window - 1e-6
            self.accepted = {k: v for k, v in self.accepted.items() if v[0] >= horizon}
            self._prune_at = max(4096, 2 * len(self.accepted))   # amortised O(1)

    def count_plan(self) -> None:
        """A new target was planned (live, or read back from the journal): a move without a
        new bearing since the last plan is one more blind move, one after a bearing none."""
        self.blind_moves = self.blind_moves + 1 if self.bearings_used == self.bearings_at_plan else 0
        self.bearings_at_plan = self.bearings_used

    def handed_back(self) -> None:
        """Its operator hands it back (a resume, live or read back from the journal): the
        service's again, its moves without a bearing counted from 0, and a step it was on
        given up (driving to its target, or arrived and awaiting its bearing): that target
        was planned from where the vehicle was when the operator took it, and the vehicle is
        where the operator left it, so the service plans afresh from there. The targets it sent
        before are no longer what the vehicle holds: the destination it reports until the
        service's next target is its operator's, handed back with it (a restart reads the
        hand-back the same way, so that report is no takeover after it either)."""
        self.control, self.control_reason, self.blind_moves = Control.SERVICE, "", 0
        self.operator_since, self.handback_at = None, None
        if self.phase in (Phase.MOVING, Phase.AWAITING_BEARING):
            self.phase, self.target, self.plan_time, self.arrival_time = Phase.IDLE, None, None, None
        self.reports.forget()
        self.reports.stop_waiting()   # a human handed it back: no wait from before overrules that

    def taken_over(self, reason: str, since: float | None) -> None:
        """Its operator took it (live, or read back from the journal): ``since``, vehicle clock s
        it was taken at (:attr:`operator_since`; None: not known)."""
        self.control, self.control_reason, self.operator_since = Control.OPERATOR, reason, since

    def takeover_fact(self, since: float) -> dict[str, Any]:
        """What a takeover's journal event keeps of the step it cuts short, for a restart to be
        where the live service is (:meth:`restore_arrival`): ``since`` (vehicle clock s it was
        taken at, when known), ``arrived`` (vehicle clock s of its arrival at the service's
        target, when it awaited the step's bearing) and ``samples``, the telemetry samples
        [t s, x, y] no pose or update of the journal holds, that a bearing taken by then is
        placed from: the one the arrival was seen at and the newest."""
        fact: dict[str, Any] = {} if not math.isfinite(since) else {"since": since}
        samples = [self.telemetry[-1]] if self.telemetry else []
        if self.phase == Phase.AWAITING_BEARING and self.arrival_time is not None:
            fact["arrived"] = self.arrival_time
            first = next((s for s in self.telemetry if s[0] >= self.arrival_time - 1e-6), None)
            if first is not None and first is not samples[0]:
                samples.insert(0, first)
        if samples:
            fact["samples"] = [[float(c) for c in s[:3]] for s in samples]
        return fact

    def restore_arrival(self, arrived: float, now: float) -> None:
        """A journaled takeover says it had arrived at its restored target, at vehicle clock s
        ``arrived``: it awaits the step's bearing again, as the live service's vehicle does
        (a bearing taken by :attr:`operator_since` completes the step, :meth:`completes_step`).
        Its :attr:`arrival_wall` is ``now``, the restart's clock, not the arrival's: the bearing
        timeout, its one reader, is judged only on a ready link, which an operator's vehicle
        never has, and the hand-back gives the step up, so no timeout counts from it."""
        if self.phase == Phase.MOVING and self.target is not None:
            self.phase, self.arrival_time, self.arrival_wall, self.plan_time = \
                Phase.AWAITING_BEARING, arrived, now, None

    def completes_step(self, t: float) -> bool:
        """A bearing taken at vehicle time ``t`` s completes its step: it arrived and awaits
        one, ``t`` is at or after the arrival, and the service had the vehicle when it was
        taken (one its operator had by then is kept as any bearing: the operator may have
        driven it off the target, and the step is given up at the hand-back)."""
        if self.phase != Phase.AWAITING_BEARING or self.arrival_time is None or t < self.arrival_time - 1e-6:
            return False
        return self.control == Control.SERVICE or (self.operator_since is not None and t <= self.operator_since + 1e-6)

    def starved(self, limit: int) -> bool:
        """Its next move would be one more than ``limit`` in a row without a new bearing."""
        return self.bearings_used == self.bearings_at_plan and self.blind_moves >= limit

    def shows_own(self, mode: int | None, armed: bool) -> bool:
        """A heartbeat of ``mode`` / ``armed`` shows the change the service commanded itself."""
        want = self.own_change
        return want is not None and (want[0] is None or want[0] == mode) and (want[1] is None or want[1] == armed)

    def seen(self, key: tuple) -> float | None:
        """The azimuth accepted under ``key``, or None."""
        hit = self.accepted.get(hash(key))
        return None if hit is None else hit[1]

    def telemetry_period(self) -> float:
        """s (vehicle clock) between its telemetry samples: the median of the last 8
        intervals; 0 with fewer than two samples. Computed once per newest sample."""
        n = len(self.telemetry)
        if n < 2:
            return 0.0
        newest = self.telemetry[-1]
        if self._period[0] is newest:   # the cache keeps the sample alive: no other can be it
            return self._period[1]
        period = median_gap([self.telemetry[i][0] for i in range(max(0, n - 9), n)])
        self._period = (newest, period)
        return period

    @property
    def telemetry_time(self) -> float:
        return self.telemetry[-1][0] if self.telemetry else -math.inf

    @property
    def newest_time(self) -> float:
        """Vehicle clock s of the newest sample known: live telemetry, else (just after a
        restart of ours) the newest journaled pose."""
        return self.telemetry_time if self.telemetry else float(self.pose_times[-1]) if self.pose_times else -math.inf

    def samples_around(self, t: float) -> tuple[tuple | None, tuple | None]:
        """The telemetry samples (t s, x, y) around vehicle time ``t``: the newest at or before
        it and the one after that (None where there is none), scanned from the newest end
        (bearings are nearly always recent, so O(1)). Before the first live sample after a
        restart, the :attr:`anchors` older than it are samples too."""
        after = None
        for s in reversed(self.telemetry):
            if s[0] <= t + 1e-9:
                return s, after
            after = s
        for a in reversed(self.anchors):
            if after is not None and a[0] >= after[0]:
                continue   # not older than the live telemetry: the vehicle's own samples say more
            if a[0] <= t + 1e-9:
                return a, after
            after = a
        return None, after

    @property
    def anchor(self) -> tuple[float, float, float] | None:
        """The newest of the :attr:`anchors` (None: not restarted)."""
        return self.anchors[-1] if self.anchors else None

    def belief_at(self, t: float) -> tuple[float, float] | None:
        """Believed (x, y) at vehicle time t: between two samples (:meth:`samples_around`)
        interpolated linearly in the vehicle's clock; the newest sample for a time after
        them all, the oldest one kept for a time before them all; None without telemetry."""
        if not self.telemetry:
            return None
        before, after = self.samples_around(t)
        if before is None or after is None:
            s = before or after
            return (s[1], s[2])
        w = min(max((t - before[0]) / (after[0] - before[0]), 0.0), 1.0)
        return (before[1] + w * (after[1] - before[1]), before[2] + w * (after[2] - before[2]))

    def to_dict(self, now: float, heard: float | None) -> dict[str, Any]:
        """Its ``service/state`` entry at clock s ``now``; ``heard``: when its autopilot's
        heartbeat last arrived (:meth:`VehicleControl.heard_at`)."""
        return {
            "link": self.link, "phase": self.phase, "control": self.control, "control_reason": self.control_reason,
            "mode": self.mode, "armed": self.armed,
            "heartbeat_age": None if heard is None else round(now - heard, 3),
            "steps": self.steps, "target": self.target, "heading": self.heading,
            "position": list(self.telemetry[-1][1:]) if self.telemetry else None,
            "poses": len(self.pose_times) if self.pose_times is not None else 0,
            "origin": None if self.origin is None else list(self.origin),
            "other_systems": sorted(self.other_systems), "other_components": sorted(self.other_components),
            "other_autopilots": sorted(self.other_autopilots), "not_rover": self.not_rover,
            "configure_commands": self.configure_commands, "commands_unanswered": self.commands_unanswered,
            "moves_without_bearing": self.blind_moves,
            "status_text": self.status_text,
        }



class VehicleControl:
    """The link and mission controller (mixed into ServiceCore; uses its vehicles,
    journal, estimator, outputs and encoder). Its parts, each with the state it alone uses:
    :attr:`telemetry_rates` (:class:`~robustloc.service.telemetry_rates.TelemetryRates`),
    :attr:`failsafe_watch` (:class:`~robustloc.service.failsafe_watch.FailsafeWatch`),
    :attr:`destination_watch` (:class:`~robustloc.service.target_reports.DestinationWatch`),
    :attr:`origin_watch` (:class:`~robustloc.service.origins.OriginWatch`),
    :attr:`source_filter` (:class:`~robustloc.service.sources.SourceFilter`),
    :attr:`reboot_watch` (:class:`~robustloc.service.reboots.RebootWatch`),
    :attr:`step_budget` (:class:`~robustloc.service.budgets.StepBudget`),
    :attr:`asks` (:class:`~robustloc.service.asks.VehicleAsks`),
    :attr:`handover` (:class:`~robustloc.service.handover.Handover`),
    :attr:`own_changes` (:class:`~robustloc.service.own_changes.OwnChanges`). What stays here
    is the state machines themselves: a message's dispatch, a heartbeat's steps, a telemetry
    sample, configuring a vehicle (GUIDED, armed), its targets and the mission's transitions."""

    def _start_vehicle_control(self) -> None:
        """Make the parts (before anything is restored or handled)."""
        self.telemetry_rates = TelemetryRates(self)
        self.failsafe_watch = FailsafeWatch(self)
        self.destination_watch = DestinationWatch(self)
        self.origin_watch = OriginWatch(self)
        self.source_filter = SourceFilter(self)
        self.reboot_watch = RebootWatch(self)
        self.step_budget = StepBudget(self)
        self.asks = VehicleAsks(self)
        self.handover = Handover(self)
        self.own_changes = OwnChanges(self)

    def heard_at(self, vs: VehicleState) -> float | None:
        """Clock s the vehicle's autopilot's heartbeat last arrived: the transport's stamp
        (:attr:`ServiceCore.heard`, made before the heartbeat queues, whatever the backlog),
        or when the worker took it where nothing stamps it (a core driven directly); None
        before the worker has taken one. The link's liveness and ``heartbeat_age`` alike."""
        return None if vs.hb_wall is None else self.heard.get(vs.vehicle, vs.hb_heard)

    def _send_command(self, vs: VehicleState, cmd: autopilot.Command) -> None:
        """Send ``cmd`` to the vehicle's autopilot (system ``vs.vehicle``, ``autopilot_component``).
        Only one that went out is waited on for an answer (``commands_unanswered``, the signing
        hint's count): one the outputs withheld (False: another service on the prefix) was
        never the vehicle's to answer."""
        sent = self.out.send(vs.vehicle, autopilot.encode(self.mav, vs.vehicle, cmd, self.config.autopilot_component))
        if sent is not False and isinstance(cmd, autopilot.ACKED_COMMANDS):
            vs.commands_unanswered += 1

    def _on_command_ack(self, vs: VehicleState, ack: CommandAck, now: float, arrived: float) -> None:
        """A COMMAND_ACK of its autopilot, taken at ``now``, that arrived at ``arrived`` (clock s).
        One to another system answers a ground station's command on a link the service hears
        (one that drives the vehicle, accepted, is a takeover); one to the service answers its
        commands, whatever it says (``commands_unanswered`` from 0), and goes to the request it
        answers (the origin's, the telemetry rate's); a refusal of any other is named, and one
        of its own HOLD (or disarm) is no longer expected."""
        if ack.for_other_than(self.config.system_id):
            # another ground station's command, answered on a link the service hears
            self.counters["mavlink.ack_for_other"] += 1
            if ack.accepted and ack.command in TAKEOVER_ACKS:
                vs.station_heard = (ack.target_system, arrived)
                self.handover.by_station(vs, f"system {ack.target_system} commanded it "
                                           f"({autopilot.command_name(ack.command)}, accepted)")
            return
        vs.commands_unanswered = 0   # it answers the service's commands (whatever it answered)
        if ack.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.telemetry_rates.on_ack(vs, ack, now)
        elif not self.origin_watch.on_request_ack(vs, ack) and not ack.accepted:   # not the origin's answer
            if vs.own_change is not None and ack.command in (M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM):
                vs.own_change = None   # its own HOLD (or disarm) refused: no heartbeat will show it
            self.reject("mavlink", f"vehicle {vs.vehicle} refused command {ack.command}: result {ack.result}")

    def handle_mavlink(self, vehicle: int, msg: Any, now: float, late: bool = False,
                       arrived: float | None = None) -> None:
        """A parsed MAVLink message from ``vehicle``'s link: counted by type, then its
        telemetry value (bridges.autopilot.decode) drives the vehicle's state. ``late``: the
        frame was sent well before it came (:attr:`MavlinkLink.late`: after an outage the
        outage's frames come first, oldest first, from the vehicle's cache or queued on the
        way); the vehicle is judged on it in order, but configured and commanded again only
        once its frames are live (a GUIDED early in the burst is not its state now when an
        operator's MANUAL follows in it). ``arrived``: clock s the transport delivered it
        (service.daemon stamps each before it queues; None: ``now``, nothing stamped it).
        Whatever is judged from the time between two of the vehicle's messages (a silence
        before a heartbeat, how long its telemetry stays behind) is judged on their arrivals:
        a worker that stalled, then took what queued meanwhile at once, does not stretch or
        squeeze the vehicle's own timing."""
        arrived = now if arrived is None else arrived
        vs = self.vehicles.get(vehicle)
        if vs is None:
            self.counters["mavlink.unknown_vehicle"] += 1
            return
        if not self.source_filter.takes(vs, msg):
            return
        vs.catching_up = late
        vs.quiet_longest = max(vs.quiet_longest, arrived - vs.arrived_last)
        vs.arrived_last = max(vs.arrived_last, arrived)
        if late:
            self.counters["mavlink.late"] += 1
        self.counters[f"mavlink.{msg.get_type()}"] += 1
        tm = autopilot.decode(msg)
        if isinstance(tm, Heartbeat):
            self._on_heartbeat(vs, tm, now, arrived)
        elif isinstance(tm, LocalPosition):
            self._on_position(vs, tm, now, arrived)
        elif isinstance(tm, Attitude):
            if vs.link != Link.REBOOTED and tm.time < vs.newest_time - ATTITUDE_CLOCK_BACK:
                # its clock far behind its position's: ArduPilot sends ATTITUDE from its boot, but
                # LOCAL_POSITION_NED only once its EKF has an origin, so a reboot shows here first
                self.counters["mavlink.attitude_clock_back"] += 1
                self.reboot_watch.clock_back(vs, tm.time, now, arrived)
            if math.isfinite(tm.yaw) and abs(tm.yaw) <= 2 * math.pi:
                vs.yaw = tm.yaw
                vs.rates.attitude(tm.time)
                vs.attitude_seen = True
                if not vs.registered and vs.first_position is not None and vs.link != Link.REBOOTED:
                    self._register_and_release(vs, now)
                    self._release_held(vs, now)
            else:
                self.reject("mavlink", f"vehicle {vehicle} ATTITUDE yaw {tm.yaw!r} out of range", publish=False)
        elif tm is not None:
            self._on_report(vs, tm, now, arrived)

    def _on_report(self, vs: VehicleState, tm: Any, now: float, arrived: float) -> None:
        """A message of the vehicle's autopilot, taken at ``now``, that arrived at ``arrived`` (clock
        s), that is neither its heartbeat nor a telemetry sample: each to the part it tells (its
        origin, a command's answer, its destination, a mission's item or ack, its clock's Unix
        time, a failsafe parameter, its words)."""
        if isinstance(tm, GlobalOrigin):
            self.origin_watch.on_origin(vs, tm, rebooted=vs.link == Link.REBOOTED)
        elif isinstance(tm, CommandAck):
            self._on_command_ack(vs, tm, now, arrived)
        elif isinstance(tm, ReportedTarget):
            self.destination_watch.on_reported_target(vs, tm, now, arrived)
        elif isinstance(tm, MissionRequest):
            self.destination_watch.on_mission_request(vs, tm, arrived)
        elif isinstance(tm, MissionAck):
            self.destination_watch.on_mission_ack(vs, tm, arrived)
        elif isinstance(tm, SystemTime):
            if tm.unix > 0 and math.isfinite(tm.unix):
                # time_boot_ms is floored to the ms, so every sample's unix - boot is at or
                # above the true offset: the least seen is the best estimate
                first = vs.unix_offset is None
                offset = tm.unix - tm.boot
                vs.unix_offset = offset if first else min(vs.unix_offset, offset)
                if first and vs.unmapped:   # Unix-stamped bearings waiting for the mapping
                    waiting, vs.unmapped = vs.unmapped, []
                    for b in waiting:
                        self._check_unix_bearing(vs, b, now)
        elif isinstance(tm, autopilot.ParamValue):
            self.failsafe_watch.on_param_value(vs, tm)
            self._failsafe_heard(vs, now)
        elif isinstance(tm, StatusText):
            log.debug("vehicle %d: %s", vs.vehicle, tm.text)
            vs.status_text = tm.text   # e.g. ArduPilot's "PreArm: ..." while it refuses to arm
            if self.failsafe_watch.on_status_text(vs, tm.text, arrived):
                self._failsafe_heard(vs, now)

    def _failsafe_heard(self, vs: VehicleState, now: float) -> None:
        """Something of its failsafe was heard (a word, a parameter): a wait for its words is
        judged on it (:meth:`FailsafeWatch.judge_wait`), and a vehicle judged configured."""
        if vs.failsafe.wait is not None and self.failsafe_watch.judge_wait(vs) and vs.link == Link.CONFIGURING:
            self._configure(vs, now)

    def _on_heartbeat(self, vs: VehicleState, hb: Heartbeat, now: float, arrived: float) -> None:
        """The autopilot's heartbeat, taken at ``now``, that arrived at ``arrived`` (clock s): what
        it is judged against (:func:`own_changes.judged_against`), whether it shows a change the
        service did not make (:func:`own_changes.shows_uncommanded`), the link coming up
        (:meth:`_link_up`), whose change it was (:meth:`Handover.judge_change`), then the link
        toward GUIDED and armed."""
        if vs.link == Link.LOST and vs.lost_heard is not None and arrived <= vs.lost_heard:
            # it arrived before the verdict and queued behind a backlog: not the link back, and
            # its mode is not taken either (the heartbeat that brings the link back is judged
            # against the mode known before the loss, as after any outage)
            self.counters["vehicle.heartbeat_before_lost"] += 1
            return
        silent = self._after_silence(vs, arrived)
        heard_before, vs.hb_wall, vs.hb_heard = vs.hb_heard, now, arrived
        self.origin_watch.heard(vs, now)
        before, restored, sent_before, heard_only = judged_against(vs)
        vs.mode = hb.custom_mode
        vs.armed = hb.armed
        guided = vs.mode == GUIDED and vs.armed
        if vs.reports.gate is not None and not guided:
            # out of GUIDED/armed, the wait for its reported destination has nothing left to
            # tell: the next GUIDED is judged by its mode change (the service's own or an
            # operator's), and Rover enters GUIDED with no destination to report
            vs.reports.stop_waiting()
        uncommanded = shows_uncommanded(vs, before, restored)
        if vs.link in (Link.WAITING, Link.LOST):
            self._link_up(vs, now, arrived, after_restart=restored or sent_before,
                          as_heard=heard_only and not uncommanded)
        if before is not None and not before[1] and vs.armed and \
                vs.mode not in (GUIDED, autopilot.Mode.INITIALISING) and vs.control == Control.SERVICE:
            # armed in a pilot's mode: the service arms only in GUIDED (_configure), so someone
            # else armed it to drive, whether or not a mission runs (as when first heard armed)
            self.handover.take(vs, f"armed in mode {vs.mode} without a command of the service")
        if (uncommanded and self.handover.watching(vs)) or (
                vs.link == Link.READY and not guided and self.handover.commanding(vs)):
            # the service did not command this: a pilot, a ground station, a failsafe, a reboot
            self.handover.judge_change(vs, before, restored, silent, heard_before, now, arrived)
            if vs.link == Link.READY:
                self._left_guided(vs)
        if self.mission == Mission.COMPLETED and vs.link in (Link.CONFIGURING, Link.READY, Link.CONNECTED):
            # the mission is over (it never runs again): the link says what the vehicle is in
            vs.link = Link.READY if guided else Link.CONNECTED
        if vs.link == Link.CONFIGURING:
            self._configure(vs, now)

    def _after_silence(self, vs: VehicleState, arrived: float) -> bool:
        """A heartbeat of ``vs`` that arrived at ``arrived`` came after BOOT_SILENCE s without one
        (or is its first). An autopilot is silent while it boots: only a heartbeat that arrived
        after a silence can be its first (not one that came in its steady rhythm while the
        worker was stuck); after a silence of all its messages, its rates are measured again."""
        silent = vs.hb_heard is None or arrived - vs.hb_heard > BOOT_SILENCE
        quiet, vs.quiet_longest = vs.quiet_longest, 0.0
        if silent and vs.hb_heard is not None and quiet > BOOT_SILENCE:
            # maybe its boot (all of it silent, not a heartbeat lost beside its telemetry)
            self.telemetry_rates.after_silence(vs)
        return silent

    def _link_up(self, vs: VehicleState, now: float, arrived: float, after_restart: bool, as_heard: bool) -> None:
        """The first heartbeat of ``vs`` (waiting), or the one that brings its lost link back, or
        the first after a restart of ours (``after_restart``): configuring, its clock to be seen
        going on, and one armed in a pilot's mode is its operator's (``as_heard``: judged as when
        first heard, the journal holding only what was heard before its link was lost)."""
        back = vs.link == Link.LOST
        log.info("vehicle %d heartbeat %s", vs.vehicle, "back" if back else "seen")
        if back:
            self.counters["vehicle.heartbeat_back"] += 1
        # after a lost link, or a restart of ours with its telemetry restored from the
        # journal, the vehicle may have rebooted meanwhile: see its clock go on first
        vs.clock_checked = not (vs.telemetry or vs.pose_times)
        vs.link = Link.CONFIGURING
        if back or after_restart:   # the service's link to it was down: lost, or the service was
            vs.back_wall, vs.back_after_restart = arrived, after_restart
            if vs.mode == GUIDED and vs.armed and vs.control == Control.SERVICE:
                # its destination may be an operator's now: seen before any target is sent
                self.destination_watch.await_report(vs, arrived, now)
            elif as_heard and vs.armed and vs.control == Control.SERVICE and \
                    vs.mode not in (GUIDED, autopilot.Mode.INITIALISING):
                # the journal shows only what was heard before its link was lost (handed back, or
                # first heard, not yet GUIDED and armed): the same armed pilot's mode may be a
                # station's made since (a HOLD over a HOLD) or its failsafe's, as when first heard
                self.handover.take(vs, f"armed in mode {vs.mode} when heard after the restart, its link "
                                       "lost before it while not yet GUIDED and armed by the service")
        elif vs.armed and vs.mode not in (GUIDED, autopilot.Mode.INITIALISING):
            # armed in a pilot's mode when first heard, and not by the service (the
            # journal shows it left it no such state): its operator's. Armed in GUIDED,
            # the mode an autopilot takes a guidance computer's targets in, it waits for
            # one (the service's earlier session, or an operator who set it up for it)
            self.handover.take(vs, f"armed in mode {vs.mode} when first heard: armed by someone else, "
                                   "not by the service")
        if not back and self.mission == Mission.IDLE and self.config.autostart:
            self._set_mission(Mission.RUNNING, f"autostart: vehicle {vs.vehicle} heard")

    @staticmethod
    def _left_guided(vs: VehicleState) -> None:
        """A ready ``vs`` left GUIDED/armed without a command of the service: configuring, its
        clock to be seen going on (said once: a takeover's own line, :meth:`Handover.take`,
        already says whose it is)."""
        log.log(logging.INFO if vs.control == Control.OPERATOR else logging.WARNING,
                "vehicle %d left GUIDED/armed (%s, %s)", vs.vehicle, autopilot.mode_name(vs.mode),
                "armed" if vs.armed else "disarmed")
        vs.link = Link.CONFIGURING
        vs.clock_checked = not (vs.telemetry or vs.pose_times)

    def _on_position(self, vs: VehicleState, pos: LocalPosition, now: float, arrived: float) -> None:
        vehicle = vs.vehicle
        if vs.link == Link.REBOOTED:
            self.counters["mavlink.telemetry_after_reboot"] += 1
            return
        t, x, y = pos.time, pos.x, pos.y
        if not (math.isfinite(x) and math.isfinite(y)):
            self.reject("mavlink", f"vehicle {vehicle} LOCAL_POSITION_NED not finite")
            return
        if max(abs(x), abs(y)) > MAX_COORDINATE:
            self.reject("mavlink", f"vehicle {vehicle} LOCAL_POSITION_NED ({x:.3g}, {y:.3g}) m implausible")
            return
        coarse = float32_problem(max(abs(x), abs(y)), self._tolerance())
        if coarse is not None:
            self._refuse_coarse(vs, x, y, coarse)
            return
        vs.position_refused = None
        if t < vs.newest_time:
            self.counters["mavlink.telemetry_out_of_order"] += 1
            self.reboot_watch.clock_back(vs, t, now, arrived)
            return
        if vs.telemetry and vs.link != Link.LOST and t > vs.telemetry_time + MAX_TELEMETRY_JUMP:
            self.reject("mavlink", f"vehicle {vehicle} LOCAL_POSITION_NED time {t:.3f} s jumps "
                                   f"{t - vs.telemetry_time:.0f} s ahead")
            return
        if clock_restarted(vs, t, arrived):
            self.reboot_watch.rebooted(vs, t, now, how=f"its clock restarted: {t:.3f} s came "
                                                       f"{vs.newest_time + arrived - vs.newest_arrived - t:.1f} s "
                                                       f"behind its clock carried on from {vs.newest_time:.3f} s")
            return
        if vs.back_since is not None:
            self.reboot_watch.went_on_after_falling_behind(vs, arrived)
        vs.back_since, vs.back_count = None, 0
        vs.telemetry.append((t, x, y))
        vs.newest_arrived = arrived
        if vs.boot_like is not None:   # its clock went on: no reboot, someone else's change
            self.reboot_watch.judge_boot_like(vs)
        if vs.suspect:   # the clock went on after all: check them as they came
            suspect, vs.suspect = vs.suspect, []
            for b, unix_time in suspect:
                self._check_bearing(vs, b, now, unix_time)
        if not vs.clock_checked:
            vs.clock_checked = True
            if vs.link == Link.CONFIGURING:
                self._configure(vs, now)
        if not vs.registered:
            self._before_registered(vs, t, x, y, now)
        self._check_arrival(vs, now)
        self._retry_withheld(vs, now)
        self._release_held(vs, now)

    def _refuse_coarse(self, vs: VehicleState, x: float, y: float, coarse: str) -> None:
        """A LOCAL_POSITION_NED at (``x``, ``y``) m that float32 cannot carry to the arrival
        tolerance (``coarse``: why): refused, named once, then only counted until one is taken."""
        if vs.position_refused is None:
            self.reject("mavlink", f"vehicle {vs.vehicle} LOCAL_POSITION_NED ({x:.6g}, {y:.6g}) m cannot be flown: "
                                   f"{coarse}")
        else:
            self.counters["rejected.mavlink"] += 1
        vs.position_refused = coarse   # health says so until a position is taken again

    def _before_registered(self, vs: VehicleState, t: float, x: float, y: float, now: float) -> None:
        """A telemetry sample (``t`` s, ``x``, ``y`` m) of a vehicle whose start pose is not
        registered yet. The start pose is the first position and the vehicle's heading: a
        body-frame bearing at it is turned by the heading, so it waits for the vehicle's ATTITUDE
        (LOCAL_POSITION_NED often comes first), at most ATTITUDE_GRACE s of its clock (or
        ATTITUDE_WALL_GRACE s of the service's: ServiceCore.tick); a world-frame bearing does not
        wait (BearingIntake._admit)."""
        if vs.first_position is None:
            vs.first_position, vs.first_position_wall = (t, x, y), now
        if vs.attitude_seen or any(b.frame == "world" for b, _unix in vs.early):
            self._register_and_release(vs, now)
        elif t - vs.first_position[0] >= ATTITUDE_GRACE:
            self._register_without_heading(vs, now)

    def _check_arrival(self, vs: VehicleState, now: float) -> None:
        """A moving vehicle whose newest telemetry sample is within ``arrival_tolerance`` of its
        target has arrived: it awaits the bearing that completes its step. Only while the
        service drives it: an operator who drives it there made no step of the service's."""
        if vs.phase != Phase.MOVING or vs.target is None or not vs.telemetry or vs.control != Control.SERVICE:
            return
        t, x, y = vs.telemetry[-1]
        if math.hypot(x - vs.target[0], y - vs.target[1]) <= self._tolerance():
            # at the target: after a restart the bearing may predate this sample, so any
            # bearing after the plan was made completes the step
            arrival = t if vs.plan_time is None else min(t, vs.plan_time + 1e-3)
            vs.phase, vs.arrival_time, vs.arrival_wall = Phase.AWAITING_BEARING, arrival, now
            vs.plan_time = None

    def _register_without_heading(self, vs: VehicleState, now: float) -> None:
        """No ATTITUDE ATTITUDE_GRACE s of the vehicle's clock after its first position (or
        ATTITUDE_WALL_GRACE s of the service's when its telemetry stopped): the start pose at
        heading 0, counted."""
        self.counters["vehicle.no_attitude"] += 1
        log.warning("vehicle %d: no ATTITUDE after its first position: its start heading is taken as 0 "
                    "(a body-frame bearing at the start pose is turned by it)", vs.vehicle)
        self._register_and_release(vs, now)

    def _register_and_release(self, vs: VehicleState, now: float) -> None:
        """Register the vehicle's start pose (its first position, its yaw now); then the
        bearings that came before it are checked, in the order they came."""
        self._register(vs, *vs.first_position)
        early, vs.early = vs.early, []
        for b, unix_time in early:
            self._check_bearing(vs, b, now, unix_time)

    def _configure(self, vs: VehicleState, now: float) -> None:
        """Toward GUIDED and armed: observe, and command only a vehicle the service
        controls while the mission runs (a ground station's choice stands otherwise)."""
        if vs.failsafe.wait is not None and not self.failsafe_watch.judge_wait(vs):
            return   # the vehicle's words of its failsafe may still come
        if not vs.clock_checked or self.input_behind or vs.catching_up:
            return   # until a telemetry sample in order (:meth:`handle_mavlink`); until caught up (also on its frames)
        if vs.own_change is not None:
            if self.waits.waited(vs.own_change[2], now) <= self.config.heartbeat_timeout:
                return   # its own HOLD (or disarm) is on the way: the last heartbeat predates it
            vs.own_change = None   # no heartbeat showed it: lost on the way, or refused
            self.counters["vehicle.own_change_unseen"] += 1
        if vs.mode == GUIDED and vs.armed and vs.control == Control.SERVICE:
            if vs.journaled_link != "ready":   # a restart judges the vehicle against it (left_as)
                self.journal.append("control", link_fact(vs, "ready", "GUIDED and armed"), vehicle=vs.vehicle)
                vs.journaled_link, vs.lost_at_restart = "ready", False
            vs.link, vs.ready_wall, vs.commanded = Link.READY, now, True
            vs.configure_commands = 0
            log.info("vehicle %d ready (GUIDED, armed)", vs.vehicle)
            if self.mission == Mission.RUNNING:
                self._resume_vehicle(vs, now)
            return
        if vs.control != Control.SERVICE or self.mission != Mission.RUNNING or vs.phase == Phase.NO_BEARINGS:
            return   # an operator's, no mission, or held until a bearing comes
        if vs.mode == GUIDED and not self.waits.drained_to_handback(vs, now):
            return   # armed next, after a target where it is: its newest sample once its frames from before are taken
        if now - vs.last_command_wall < self.config.command_retry:
            return
        vs.last_command_wall = now
        vs.configure_commands += 1
        if vs.mode != GUIDED:
            self.counters["command.set_mode"] += 1
            vs.guided_asked = True
            self._send_command(vs, SetMode(GUIDED))
        else:
            self._stay_where_it_is(vs, now)
            self.counters["command.arm"] += 1
            self._send_command(vs, Arm(True))

    def _stay_where_it_is(self, vs: VehicleState, now: float) -> None:
        """Before ``vs`` is armed in GUIDED with no move of the service's to drive on (not
        moving to, nor at, a target of its own): a target where it is (its newest sample),
        when it may hold another destination (it made steps, or reported one). Rover keeps its GUIDED
        destination across a disarm (docs/ardupilot.md, section 5): armed again, it drives on to
        the one it held (the service's from before its operator disarmed it, or the
        operator's) until the service's next target, planned once it is ready, comes. Rover
        takes a GUIDED target while disarmed; this one is the service's (reported, it is its
        own) and holds it where it is. After a hand-back it waits, as the first plan does, for
        the frames of the vehicle from before it (:meth:`_configure`,
        :meth:`InputWaits.drained_to_handback`): a sample decoded late is no longer where it is."""
        if (vs.target is not None and vs.phase in (Phase.MOVING, Phase.AWAITING_BEARING, Phase.COMPLETING)) \
                or not vs.telemetry or (vs.steps == 0 and vs.reports.last is None):
            return   # its own target (the move, or at it: a target there would make it take another bearing)
        t, x, y = vs.telemetry[-1]
        if not vs.reports.own or vs.reports.own[-1] != (x, y):
            # journaled before it goes (a ``target`` event), as a plan is: a restart before the
            # next plan knows it as the service's own (Recovery._sent), and judges the
            # destination the vehicle reports then against it, not against nothing
            self.journal.append("target", {"target": [x, y], "time": t, "reason": "where it is, before arming"},
                                vehicle=vs.vehicle)
        vs.reports.expect(x, y, now)
        self.counters["command.stay"] += 1
        self.out.send(vs.vehicle, autopilot.position_target(vs.vehicle, x, y, int(1000 * vs.telemetry_time),
                                                            self.config.autopilot_component))

    def _retry_withheld(self, vs: VehicleState, now: float) -> None:
        """The one re-try of what :meth:`_resume_vehicle` left for later
        (:attr:`VehicleState.resume_pending`: a restored target waiting for live telemetry,
        a target held back by the report gate), once the vehicle is ready and the mission
        runs: on each telemetry sample, when the vehicle reports its own destination, and
        when the gate's time runs out (tick)."""
        if vs.resume_pending and vs.link == Link.READY and self.mission == Mission.RUNNING:
            vs.resume_pending = False
            self._resume_vehicle(vs, now)

    def _resume_vehicle(self, vs: VehicleState, now: float) -> None:
        if vs.phase in (Phase.DONE, Phase.OUT) or not vs.registered:
            return
        if vs.phase == Phase.MOVING and vs.target is not None:
            if not vs.telemetry:
                # just restarted: the vehicle may already be at the target (and its bearing on
                # the way); decide on the first telemetry sample instead of re-sending blindly
                vs.resume_pending = True
                return
            self._send_target(vs, now, resend=True)
        elif vs.phase == Phase.AWAITING_BEARING:
            pass  # arrived: re-sending would make the vehicle take another bearing
        elif vs.phase == Phase.IDLE:
            if not self.waits.drained_to_handback(vs, now):
                # handed back with its frames from before still untaken: planned on the newest
                # of them once they are (_retry_withheld on a sample, or the tick)
                vs.resume_pending = True
                self.counters["vehicle.handback_waited"] += 1
                return
            self._plan_and_send(vs, now)

    def _set_mission(self, state: Mission, reason: str, also: list | None = None,
                     then: Callable[[], None] | None = None) -> None:
        """Enter ``state`` because of ``reason``, journaled first (with the events ``also``,
        (kind, vehicle, payload), in the same transaction; ``then``: the changes they record,
        made once it is durable, before the mission's)."""
        ending = state in (Mission.COMPLETED, Mission.STOPPED) and self.mission in (Mission.RUNNING, Mission.PAUSED)
        event = {"state": state, "reason": reason}
        if ending:
            event["on_complete"] = self.config.on_complete
        self.journal.append_many(list(also or []) + [("mission", None, event)])
        if then is not None:
            then()
        self.mission, self.mission_reason = state, reason
        log.info("mission %s: %s", state, reason)
        if ending:
            self.own_changes.end_of_mission(reason)

    def shutdown(self) -> None:
        """The service is stopping (SIGTERM, Ctrl-C): a running mission's vehicles get the
        ``on_complete`` action, so none is left driving toward a target with nobody
        watching; the mission stays running in the journal and a restart resumes it. A round
        held open (``rounds``) is journaled first."""
        self.closing = True    # a held round is journaled below without deciding anything
        if self.config.rounds and self._staged:
            self.flush(self.clock(), force=True)
        if self.mission in (Mission.RUNNING, Mission.PAUSED):
            self.own_changes.end_of_mission("service shutting down")
        if self._suppressed:       # the coalesced refusals' counts, before the outputs close
            self.publish_diagnostics()
        self.estimator_warnings.say_gate_restarts(self.clock(), force=True)   # the restarts held back, if any

    def _send_target(self, vs: VehicleState, now: float, resend: bool = False) -> None:
        if vs.link != Link.READY or vs.control != Control.SERVICE or self.mission != Mission.RUNNING:
            return
        if not self.destination_watch.gate_open(vs, now):
            if vs.reports.gate is not None:
                # after an outage: its reported destination first (:meth:`DestinationWatch.on_reported_target`)
                vs.resume_pending = True   # :meth:`_retry_withheld`
            return
        x, y = vs.target
        vs.target_wall, vs.resume_pending = now, False   # nothing left for later (_retry_withheld)
        self.counters["command.target_resent" if resend else "command.target"] += 1
        stamp = int(1000 * (vs.telemetry_time if vs.telemetry else 0.0))
        vs.reports.expect(x, y, now)
        # encode(GoTo(x, y, stamp))
        self.out.send(vs.vehicle, autopilot.position_target(vs.vehicle, x, y, stamp, self.config.autopilot_component))
        self.out.commands_sent()
