"""Whether a failsafe's mode seen as the service's link to a vehicle came back is the
vehicle's own GCS failsafe for that lost link (``auto_resume_after_own_failsafe``).

Only a failsafe's mode (FAILSAFE_MODES, still armed) seen just after the link came back,
and only when the vehicle's own words say it was its GCS failsafe (GCS_FAILSAFE_TEXTS), no
other ground station was heard driving it around the outage, and its failsafe parameters
(SYSID_MYGCS, FS_ACTION, read with PARAM_REQUEST_READ) say it watched the service's
heartbeat and entered that mode (:func:`failsafe_evidence`): anything else, or nothing
known, and the human wins. Until the words come (at most ``heartbeat_timeout`` s of
arrivals) nothing is sent to it. :class:`FailsafeWatch` is the part of
:class:`~robustloc.service.vehicles.VehicleControl` that does it; what each vehicle said
and its parameters are its :class:`FailsafeFacts` (``VehicleState.failsafe``).
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from robustloc.bridges import autopilot

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")

#: how many times (``command_retry`` s apart) the service reads a vehicle's failsafe parameters
#: (:meth:`FailsafeWatch.ask_params`) before it gives up: then they stay unknown
PARAM_READS = 5
#: the modes an autopilot's failsafe enters (ArduPilot Rover FS_ACTION: Hold, RTL, SmartRTL),
#: armed: only these, seen just after the service's link came back, can be its own failsafe's
FAILSAFE_MODES = frozenset((autopilot.Mode.HOLD, autopilot.Mode.RTL, autopilot.Mode.SMART_RTL))
#: the words ArduPilot Rover says of its GCS failsafe (Rover/failsafe.cpp, STATUSTEXT): "GCS
#: Failsafe" (WARNING) as it takes its FS_ACTION, "GCS Failsafe Cleared" (INFO) once the
#: heartbeat of its SYSID_MYGCS comes back, before any heartbeat that is not MAV_STATE_CRITICAL.
#: The words of another failsafe ("Radio Failsafe": its RC link's; "EKF failsafe!": its EKF's,
#: which enters HOLD; "Crash: Going to HOLD": its crash check's, CRASH_TEXTS) name no failsafe
#: of the service's link (:func:`failsafe_words`)
GCS_FAILSAFE_TEXTS = ("GCS Failsafe", "GCS Failsafe Cleared")
#: Rover's words of any failsafe event: "<type> Failsafe", "<type> Failsafe Cleared"
#: (Rover/failsafe.cpp), "EKF failsafe!", "EKF failsafe cleared" (Rover/ekf_check.cpp)
FAILSAFE_TEXT = re.compile(r"(?P<kind>[A-Za-z][A-Za-z0-9 ]*) failsafe(!| cleared)?", re.IGNORECASE)
#: Rover's crash check's words (Rover/crash_check.cpp, MAV_SEVERITY_EMERGENCY): "Crash: Going to
#: HOLD" as it enters HOLD (mode reason CRASH_FAILSAFE; disarmed too with FS_CRASH_CHECK 2), a
#: balance bot's "Crash: Disarming": a failsafe of its own, not of the service's link
CRASH_TEXTS = ("Crash: Going to HOLD", "Crash: Disarming")
#: what follows a takeover's reason when ``auto_resume_after_own_failsafe`` did not take the vehicle
#: back (then why not: health's ``not_resumed``)
NOT_RESUMED = "; not resumed (auto_resume_after_own_failsafe): "
#: why a failsafe's mode after an outage is not taken back when the vehicle never said it was its GCS failsafe
NO_FAILSAFE_WORDS = ('no word of a GCS failsafe from the vehicle ("GCS Failsafe" or "GCS Failsafe Cleared") '
                     "within heartbeat_timeout s of that heartbeat")
#: why not, after a restart during an outage of its link (VehicleState.lost_at_restart)
LOST_BEFORE_RESTART = ("its link was lost before the service restarted: what was heard of that outage (a ground "
                       "station driving it, its words) is not in the journal")
#: why not, when its mode changed again in the window before any word came
CHANGED_BEFORE_WORDS = "its mode changed again before it said a word of a GCS failsafe"


def failsafe_words(text: str) -> bool | None:
    """What an autopilot's STATUSTEXT says of a failsafe event, in Rover's words
    (FAILSAFE_TEXT): True, its GCS failsafe (GCS_FAILSAFE_TEXTS); False, another failsafe
    ("Radio Failsafe", "EKF failsafe!", its crash check's CRASH_TEXTS); None, no failsafe
    event ("PreArm: Throttle below failsafe", "Mode HOLD")."""
    text = text.strip()
    if text in GCS_FAILSAFE_TEXTS:
        return True
    return False if text in CRASH_TEXTS or FAILSAFE_TEXT.fullmatch(text) else None


def _cleared(text: str) -> bool:
    """Whether a failsafe's words are its end ("GCS Failsafe Cleared", "EKF failsafe cleared")."""
    return text.lower().endswith("cleared")


@dataclass
class FailsafeFacts:
    """What a vehicle said of its failsafes and its failsafe parameters."""

    #: arrival (clock s) of the autopilot's last STATUSTEXT of its GCS failsafe (:func:`failsafe_words`)
    gcs_said: float | None = None
    #: (text, arrival clock s) of its last STATUSTEXT that names another failsafe
    other_said: tuple[str, float] | None = None
    #: a failsafe's mode seen just after its link came back, with ``auto_resume_after_own_failsafe``
    #: and no word of the vehicle's yet: (the reason it is its operator's if none comes, the
    #: arrival clock s by which it must); nothing is sent meanwhile but the read of its failsafe's
    #: parameters (:meth:`FailsafeWatch.ask_params`; :meth:`FailsafeWatch.judge_wait`)
    wait: tuple[str, float] | None = None
    #: ``VehicleState.back_wall`` of the outage whose failsafe was taken back as the vehicle's own:
    #: the window after it is spent (a failsafe's mode seen next in it is a new change, a pilot's)
    taken: float | None = None
    #: the station whose heartbeat its GCS failsafe watches (its SYSID_MYGCS, or MAV_GCS_SYSID)
    #: and its FS_ACTION, as its PARAM_VALUEs said (any station's read or set: the vehicle's
    #: value either way); None: not known
    station: int | None = None
    action: int | None = None
    reads: int = 0                      # PARAM_REQUEST_READ rounds sent (:meth:`FailsafeWatch.ask_params`)
    read_wall: float | None = None      # wall s of the last of them


def failsafe_evidence(vs: VehicleState, margin: float, system_id: int, reads_left: bool) -> tuple[bool | None, str]:
    """Whether the failsafe's mode ``vs`` was found in as its link came back is its GCS failsafe
    for the service's lost link, on what was heard since the outage began (its last
    heartbeat before the loss; after a restart of ours, since the start): (True, ""): its
    own words say so (GCS_FAILSAFE_TEXTS), no other station was heard and its parameters
    agree (:func:`failsafe_setup`: read by this process, never taken from before a restart);
    (False, why not): a ground station was heard driving it from ``margin`` s before the
    outage, its words name another failsafe, its parameters do not agree, or the outage
    began before a restart of ours (LOST_BEFORE_RESTART: what the earlier process heard of
    it is gone); (None, ...): no word of it, or of its parameters, yet. Where it is not
    known, the human wins: only True lets ``auto_resume_after_own_failsafe`` take it back."""
    fs = vs.failsafe
    if vs.back_after_restart and vs.lost_at_restart:
        return False, LOST_BEFORE_RESTART
    since = -math.inf if vs.back_after_restart or vs.lost_heard is None else vs.lost_heard
    if vs.station_heard is not None and vs.station_heard[1] >= since - margin:
        return False, f"a ground station (system {vs.station_heard[0]}) was heard driving it around the outage"
    if fs.other_said is not None and fs.other_said[1] >= since:
        return False, (f'its own words name another failsafe ("{fs.other_said[0]}"), not the GCS '
                       "failsafe of the service's link")
    if fs.gcs_said is not None and fs.gcs_said >= since:
        return failsafe_setup(vs, system_id, reads_left)
    return None, ""


def failsafe_setup(vs: VehicleState, system_id: int, reads_left: bool) -> tuple[bool | None, str]:
    """Whether the failsafe's parameters of ``vs`` make its mode the GCS failsafe of the
    service's link: its GCS failsafe watches ``system_id`` (SYSID_MYGCS) and its mode is one
    FS_ACTION enters (autopilot.FS_ACTION_MODES). (None, why): not read yet, ``reads_left``;
    (False, why not) else, unknown included: the human wins."""
    fs = vs.failsafe
    if fs.station is None or fs.action is None:
        missing = " and ".join(n for n, v in (("SYSID_MYGCS", fs.station), ("FS_ACTION", fs.action)) if v is None)
        return (None if reads_left else False), f"its {missing} not known (PARAM_REQUEST_READ unanswered)"
    if fs.station != system_id:
        return False, (f"its GCS failsafe watches system {fs.station} (SYSID_MYGCS), not the "
                       f"service's {system_id}: another station's link")
    if vs.mode not in autopilot.FS_ACTION_MODES.get(fs.action, ()):
        return False, (f"{autopilot.mode_name(vs.mode)} is not what its FS_ACTION {fs.action} "
                       "enters: changed by a human")
    return True, ""


class FailsafeWatch:
    """The failsafe watch of a service (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its config, counters,
    refusals, command sender and takeover)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def ask_params(self, vs: VehicleState, now: float) -> None:
        """Read the failsafe parameters of ``vs`` (autopilot.GCS_SYSID_PARAMS, FS_ACTION) with
        PARAM_REQUEST_READ, those not known yet, ``command_retry`` s apart, at most
        PARAM_READS times (:func:`failsafe_setup` judges them; unknown, the human wins). The
        caller has found the vehicle one the service may ask
        (:meth:`VehicleAsks.failsafe_params`)."""
        core, fs = self._core, vs.failsafe
        if (fs.station is not None and fs.action is not None) or fs.reads >= PARAM_READS \
                or (fs.read_wall is not None and now - fs.read_wall < core.config.command_retry):
            return
        fs.read_wall, fs.reads = now, fs.reads + 1
        # the newer name only once the older went unanswered (a vehicle answers the one it has)
        station = autopilot.GCS_SYSID_PARAMS[:1 if fs.reads == 1 else 2]
        names = (station if fs.station is None else ()) + (("FS_ACTION",) if fs.action is None else ())
        for name in names:
            core.counters["command.param_read"] += 1
            core._send_command(vs, autopilot.ParamRead(name))
        if fs.reads == PARAM_READS:
            core.counters["vehicle.param_reads_exhausted"] += 1

    def on_param_value(self, vs: VehicleState, pv: autopilot.ParamValue) -> None:
        """A PARAM_VALUE of its autopilot: the failsafe's station or action, whoever asked; a
        value that cannot be one (not an integer in range) is refused, counted, and changes nothing."""
        if pv.name not in autopilot.GCS_SYSID_PARAMS and pv.name != "FS_ACTION":
            return
        lo, hi = (1, 255) if pv.name != "FS_ACTION" else (0, 255)
        if not (math.isfinite(pv.value) and pv.value == int(pv.value) and lo <= pv.value <= hi):
            self._core.reject("mavlink", f"vehicle {vs.vehicle} PARAM_VALUE {pv.name} {pv.value!r} is no value of it",
                              publish=False)
            return
        self._core.counters["vehicle.failsafe_param"] += 1
        if pv.name == "FS_ACTION":
            vs.failsafe.action = int(pv.value)
        else:
            vs.failsafe.station = int(pv.value)

    @staticmethod
    def on_status_text(vs: VehicleState, text: str, arrived: float) -> bool:
        """A STATUSTEXT of its autopilot that arrived at ``arrived`` (clock s): True when it
        names a failsafe event (:func:`failsafe_words`), then kept as its word of it."""
        said = failsafe_words(text)
        if said is None:
            return False
        if said:
            vs.failsafe.gcs_said = arrived
        else:
            vs.failsafe.other_said = (text.strip(), arrived)
        return True

    def evidence(self, vs: VehicleState) -> tuple[bool | None, str]:
        """:func:`failsafe_evidence` with the service's id and its reads left."""
        config = self._core.config
        return failsafe_evidence(vs, config.heartbeat_timeout, config.system_id, vs.failsafe.reads < PARAM_READS)

    def window_open(self, vs: VehicleState, arrived: float) -> bool:
        """A heartbeat that arrived at ``arrived`` (clock s) is just after the service's link
        to ``vs`` came back (lost, or the service restarted: heartbeats of the outage arrive
        first): within two ``heartbeat_timeout`` of the arrival of the heartbeat that brought
        it back, between the two arrivals (a worker that stalled, then took what queued
        meanwhile, does not bring a later mode change into it). Once its failsafe was taken
        back the window is spent: Rover's GCS failsafe, cleared, does not come again while the
        service's heartbeat reaches it, so a failsafe's mode after that is a new change."""
        return vs.back_wall is not None and vs.failsafe.taken != vs.back_wall \
            and arrived - vs.back_wall <= 2.0 * self._core.config.heartbeat_timeout

    def judge_return(self, vs: VehicleState, back: bool) -> tuple[bool, bool | None, str]:
        """A change the service did not make, seen in a heartbeat of ``vs`` (``back``: in the
        window after its link came back, :meth:`window_open`): (whether the rule applies, its
        evidence, why not). It applies to a failsafe's mode, still armed, in the window, with
        ``auto_resume_after_own_failsafe``; evidence True takes the failsafe back (the window
        is spent)."""
        auto = back and vs.armed and vs.mode in FAILSAFE_MODES and self._core.config.auto_resume_after_own_failsafe
        said, why_not = self.evidence(vs) if auto else (None, "")
        if auto and said:
            vs.failsafe.taken = vs.back_wall
        return auto, said, why_not

    def note(self, vs: VehicleState, heard_before: float | None, arrived: float) -> str:
        """What the vehicle said of a failsafe since its previous heartbeat (arrived at
        ``heard_before``; None: none) and at most ``heartbeat_timeout`` s before the heartbeat
        (arrived at ``arrived``, clock s) that shows a change the service did not make: Rover
        says "GCS Failsafe" (or "Radio Failsafe", ...) and takes the failsafe's action, whose
        heartbeat goes out at once (Rover::set_mode), so the change is most likely that
        failsafe's (a station's link lost: no heartbeat of its SYSID_MYGCS), not a person's
        command; "" when it said none. Its "... Cleared" changes no mode and is none."""
        fs, timeout = vs.failsafe, self._core.config.heartbeat_timeout
        since = arrived - timeout if heard_before is None else max(heard_before, arrived - timeout)
        text = vs.status_text.strip()
        if fs.gcs_said is not None and since <= fs.gcs_said <= arrived \
                and failsafe_words(text) and not _cleared(text):
            return (f': just before, it said "{text}": its GCS failsafe\'s action, most likely (no heartbeat of '
                    "its SYSID_MYGCS for FS_TIMEOUT s)")
        if fs.other_said is not None and since <= fs.other_said[1] <= arrived and not _cleared(fs.other_said[0]):
            return f': just before, it said "{fs.other_said[0]}": that failsafe\'s action, most likely'
        return ""

    def await_words(self, vs: VehicleState, reason: str, arrived: float) -> None:
        """Rover says "GCS Failsafe Cleared" once the service's heartbeat reaches it again (its
        "GCS Failsafe" went out while the link was down): nothing is sent until it comes, or
        ``heartbeat_timeout`` s of arrivals pass without it (``reason``: the takeover's then)."""
        timeout = self._core.config.heartbeat_timeout
        vs.failsafe.wait = (reason + NOT_RESUMED, arrived + timeout)
        self._core.counters["vehicle.failsafe_words_awaited"] += 1
        log.info("vehicle %d in %s, armed, as its link came back: nothing sent until it says it was its "
                 "GCS failsafe (at most %g s)", vs.vehicle, autopilot.mode_name(vs.mode), timeout)

    def judge_wait(self, vs: VehicleState) -> bool:
        """Judge a failsafe's mode awaiting the vehicle's words (:attr:`FailsafeFacts.wait`)
        on what has been heard (:func:`failsafe_evidence`): its GCS failsafe said in time, the
        service's again (configured as after any outage); a station heard, another failsafe
        named, or an input of the vehicle taken that arrived after the wait's end with no
        word: its operator's. True once judged (then configure it); False while it still waits."""
        fs, core = vs.failsafe, self._core
        reason, due = fs.wait
        said, why_not = self.evidence(vs)
        if said and fs.gcs_said <= due:
            fs.wait, fs.taken = None, vs.back_wall
            core.counters["vehicle.own_failsafe_said"] += 1
            log.info("vehicle %d said its GCS failsafe for the service's lost link: taken back "
                     "(auto_resume_after_own_failsafe)", vs.vehicle)
            return True
        if said is None and vs.arrived_last <= due:
            return False
        fs.wait = None
        if said is not False:
            core.counters["vehicle.failsafe_unsaid"] += 1
        core.handover.take(vs, reason + (why_not or NO_FAILSAFE_WORDS))
        return True

    def end_wait(self, vs: VehicleState, reason: str) -> None:
        """The operator hands ``vs`` to the service while its failsafe's words are awaited (a
        resume naming it): the wait ends as if they had come (nothing is left to judge), counted."""
        vs.failsafe.wait, vs.failsafe.taken = None, vs.back_wall
        self._core.counters["vehicle.failsafe_wait_resumed"] += 1
        log.info("vehicle %d: %s while the words of its failsafe were awaited: the service's, configured again",
                 vs.vehicle, reason)
