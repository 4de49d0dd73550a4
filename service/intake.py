"""Bearing intake: validation, association with the pose at its time, reordering.

Each vehicle's LOCAL_POSITION_NED (its odometry belief, in ``time_boot_ms``) is kept in a
short history; a bearing stamped ``t`` (s, vehicle clock) is attached to the belief at
``t`` (interpolated between the samples around it): a new pose (odometry step from the
last pose) when the vehicle moved, else the last pose. A bearing newer than the newest
telemetry is held until telemetry reaches its time (Zenoh keys are not ordered against
each other); an older one within ``reorder_window`` s is attached to the existing pose nearest its
time; older than that it is refused with a counted reason. Bearings before a vehicle's
first position wait (``early``), and those that come while its telemetry is behind its
newest sample (a possible reboot) wait as ``suspect`` until that resolves. Where a bearing
is placed (interpolated between two samples, in the vehicle's cadence or across a gap of
its telemetry: samples lost on the way, the service's restart; an existing pose, for a
late one) is off from where it was taken by at most a bound the vehicle's
``max_acceleration`` gives: within the arrival tolerance it keeps its sigma, beyond that
the placement's error is added to it in quadrature once the source has a range, else it is
refused: its pose is not known. Accepted bearings are *staged*: journaled and applied by the next
:meth:`ServiceCore.flush`.
"""

from __future__ import annotations

import dataclasses
import math

from robustloc.bridges.messages import Bearing, MessageError
from robustloc.errors import SHOWN_CHARS, one_line, shown
from robustloc.graphs.criteria import covariance_criteria
from robustloc.graphs.models import uniform_std
from robustloc.graphs.records import BEARING_STD_MAX
from robustloc.service.recovery import apply_event
from robustloc.service.vehicles import Link, Mission, Phase, VehicleState, bearing_key, interpolation_error

FUTURE_TOLERANCE = 5.0  # s a bearing may lead the vehicle's newest telemetry before it is refused
HOLD_TIMEOUT = 0.5      # s wall a bearing waits for telemetry to reach its time
HOLD_LEAD = 0.1         # s a bearing may lead the newest telemetry by, beyond one telemetry period, when it is judged
UNKNOWN_TELEMETRY_PERIOD = 1.0   # s assumed between telemetry samples until two have come
MAX_EARLY = 256         # bearings kept per vehicle before its first position
#: bearings stamped ahead of a vehicle's telemetry that may wait for it at once (a 100 Hz
#: sensor on a 4 Hz telemetry keeps about 50); past it one is refused, so a flood of them
#: costs neither memory nor the duplicate check's scan of what waits without bound
MAX_HELD = 256
MIN_MOVE = 1e-3         # fraction of a step below which telemetry jitter is not a move (no odometry)
MAX_PAYLOAD = 64 * 1024  # bytes of a bearing or request payload; larger ones are refused unparsed
BOOT_CLOCK_RESOLUTION = 1e-3  # s: time_boot_ms
UNIX_LOOKING = 1e9      # s: a boot-clock time this large (31 years up) is most likely Unix time
#: rad: the most a bearing's sigma is raised to for where it was placed (the estimator's largest)
PLACEMENT_SIGMA_MAX = BEARING_STD_MAX


class BearingIntake:
    """The bearing's way in (mixed into ServiceCore; uses its vehicles, counters,
    :meth:`ServiceCore.reject` and the staged list :meth:`ServiceCore.flush` commits)."""

    def handle_bearing_payload(self, key_vehicle: int | None, payload: bytes, now: float,
                               received: float | None = None, attachment: bytes | None = None) -> None:
        """A sample on ``<prefix>/<vehicle>/bearing``: authenticate, decode, check, hold or
        process. ``received``: ``time.perf_counter()`` when the transport delivered it (for
        the ``ingest_ms`` / ``service_ms`` timings of the step it starts). ``attachment``:
        the sample's, which holds the payload's MAC when ``bearing_key`` is set; then a
        bearing without a valid MAC of its key's vehicle is refused before it is parsed."""
        if received is not None and self._received is None:
            self._received = received
        if len(payload) > MAX_PAYLOAD:
            self.refuse_oversized_bearing(key_vehicle, len(payload))
            return
        if self.bearing_keys is not None:
            why = self.bearing_keys.check(key_vehicle, payload, attachment)
            if why is not None:
                self.counters[f"bearing.{why}"] += 1
                self._refuse_bearing(key_vehicle,
                    f"{'no' if why == 'unsigned' else 'a wrong'} HMAC on a bearing on vehicle "
                    f"{key_vehicle}'s key: refused")
                return
        try:
            b = Bearing.from_bytes(payload)
        except MessageError as exc:
            self._refuse_bearing(key_vehicle, f"undecodable: {exc}")
            return
        if key_vehicle is not None and key_vehicle != b.vehicle:
            self._refuse_bearing(key_vehicle, f"vehicle {b.vehicle} published on vehicle {key_vehicle}'s key")
            return
        vs = self.vehicles.get(b.vehicle)
        if vs is None:
            self.reject("bearing", f"unknown vehicle {b.vehicle}")
            return
        if vs.link == Link.REBOOTED:
            self.reject("bearing", f"vehicle {b.vehicle} rebooted: its bearings are not used", publish=False)
            return
        if self.mission == Mission.COMPLETED:
            self.reject("bearing", f"mission completed ({self.mission_reason}): bearing of vehicle {b.vehicle} "
                                   "not used", publish=False)
            return
        if b.clock == "unix":
            self._check_unix_bearing(vs, b, now)
            return
        self._admit(vs, b, now)

    def bearings_missed(self, vehicle: int | None, n: int, now: float) -> None:
        """``n`` bearings of ``vehicle`` (None: a sensor not heard yet) lost in transit that its
        publisher's cache no longer held (Zenoh's sample-miss detection): never to come,
        counted (``bearing.missed``), said on diagnostics and, for MISSED_WINDOW s, by health."""
        self.counters["bearing.missed"] += n
        vs = self.vehicles.get(vehicle) if vehicle is not None else None
        if vs is not None:
            vs.bearings_missed += n
            vs.missed_wall = now
        self.reject("vehicle", f"{'a sensor' if vs is None else f'vehicle {vehicle}'}: {n} bearing(s) lost in "
                               "transit, no longer in its sensor's cache")

    def refuse_oversized_bearing(self, key_vehicle: int | None, size: int) -> None:
        """A bearing payload of ``size`` bytes, more than MAX_PAYLOAD, on ``key_vehicle``'s key:
        refused unread (the daemon passes on only its size)."""
        self._refuse_bearing(key_vehicle, f"payload of {size} bytes exceeds {MAX_PAYLOAD}")

    def _refuse_bearing(self, vehicle: int | None, reason: str) -> None:
        """Refuse a bearing on ``vehicle``'s key (None: not known) for ``reason``: counted and
        published as any refusal, and kept on the vehicle until it has one accepted, so that
        health can say why a vehicle held for want of bearings has none."""
        self.reject("bearing", reason)
        vs = self.vehicles.get(vehicle) if vehicle is not None else None
        if vs is not None:
            vs.bearings_refused += 1
            vs.bearing_refusal = one_line(reason)   # as diagnostics keeps it (ServiceCore.reject)

    def _check_unix_bearing(self, vs: VehicleState, b: Bearing, now: float) -> None:
        """A Unix-stamped bearing on the vehicle's boot clock, through its SYSTEM_TIME; it
        waits (at most MAX_EARLY) until the vehicle has sent one with a Unix time."""
        if vs.unix_offset is None:
            if len(vs.unmapped) >= MAX_EARLY:
                self._refuse_bearing(b.vehicle,
                    f"vehicle {b.vehicle} has sent no SYSTEM_TIME with a Unix time "
                    f"(GPS time) yet: a Unix-stamped bearing cannot be tied to its clock "
                    f"({MAX_EARLY} waiting)")
                return
            vs.unmapped.append(b)
            self.counters["bearing.awaiting_system_time"] += 1
            return
        # + one ms (the boot clock's resolution): the mapped time is then at or just after the
        # true one, so it is tied to the telemetry sample at its time, not the one before
        mapped = b.time - vs.unix_offset + BOOT_CLOCK_RESOLUTION
        self._admit(vs, dataclasses.replace(b, time=mapped, clock="boot"), now, unix_time=b.time)

    def _admit(self, vs: VehicleState, b: Bearing, now: float, unix_time: float | None = None) -> None:
        """A bearing on the vehicle's boot clock: early, or checked."""
        if not vs.registered and vs.first_position is not None and b.frame == "world":
            # the start pose waits for the heading only for a body-frame bearing
            self._register_and_release(vs, now)
        if not vs.registered:
            # valid but early (Zenoh keys are not ordered against each other): kept until the
            # vehicle's first position (and its heading), at most MAX_EARLY of them
            what = "position" if vs.first_position is None else "heading (its ATTITUDE)"
            if len(vs.early) >= MAX_EARLY:
                self._refuse_bearing(b.vehicle,
                    f"vehicle {b.vehicle} has no {what} yet ({MAX_EARLY} bearings waiting)")
                return
            vs.early.append((b, unix_time))
            self.counters["bearing.before_position" if vs.first_position is None else "bearing.before_heading"] += 1
            return
        self._check_bearing(vs, b, now, unix_time)

    def _check_bearing(self, vs: VehicleState, b: Bearing, now: float, unix_time: float | None = None) -> None:
        """Check a boot-clock bearing against the vehicle's track; ``unix_time``: its stamp as
        sent, when it came Unix-stamped, so that a refusal for its time names the clock the
        sensor used (a sensor clock off the autopilot's GPS time reads as an offset there)."""
        key = bearing_key(b.sensor, b.seq, b.time, b.azimuth)
        known = vs.seen(key)
        if known is not None:
            if known == b.azimuth:
                # a re-delivery (Zenoh history after a restart, a retransmission): already journaled
                self.counters["bearing.already_journaled"] += 1
            else:   # the same bearing's key with another value: never lets it replace the first
                self.counters["bearing.conflict"] += 1
                self._refuse_bearing(b.vehicle,
                    f"{_who(b)} at {b.time:.3f} s is already "
                    f"journaled with another azimuth ({known:.6f} rad): conflict, refused")
            return
        if len(vs.held) >= MAX_HELD and b.time > vs.telemetry_time + 1e-9:   # before the scan of what waits
            self.counters["bearing.held_full"] += 1
            self._refuse_bearing(b.vehicle, f"{_who(b)}: {MAX_HELD} "
                                            "bearings stamped ahead of its telemetry already wait for it: refused")
            return
        if vs.held and any(bearing_key(h.sensor, h.seq, h.time, h.azimuth) == key for _w, h in vs.held):
            self.counters["bearing.already_held"] += 1
            return
        # until live telemetry arrives (just after a restart) the newest journaled pose is the reference
        ref = vs.newest_time
        if b.time > ref + FUTURE_TOLERANCE:
            if unix_time is not None:
                self._refuse_bearing(b.vehicle,
                    f"Unix time {_seconds(unix_time)} s is {_seconds(b.time - ref, 1)} s ahead of vehicle "
                    f"{b.vehicle}'s telemetry{_unix_clock_hint(b)}")
                return
            hint = ' (a Unix time? send it with "clock": "unix")' if b.time > UNIX_LOOKING else ""
            self._refuse_bearing(b.vehicle,
                f"timestamp {_seconds(b.time)} s is {_seconds(b.time - ref, 1)} s ahead of "
                f"vehicle {b.vehicle}'s telemetry on its boot clock" + hint)
            return
        # a Unix-stamped bearing's reason names the stamp it was sent with, then where it fell
        stamp = f"timestamp {b.time:.3f} s" if unix_time is None else f"Unix time {_seconds(unix_time)} s"
        hint = "" if unix_time is None else _unix_clock_hint(b)
        if b.time < vs.last_bearing_time - self.config.reorder_window:
            late = "out of order" if unix_time is None else f"{stamp} out of order"
            self._refuse_bearing(b.vehicle, f"{late} by {vs.last_bearing_time - b.time:.3f} s "
                                            f"> reorder window {self.config.reorder_window} s{hint}")
            return
        if b.time < vs.first_pose_time - self.config.reorder_window:
            # nothing places it; a sensor started before the service has a cache of such ones
            hint = "" if unix_time is None else _unix_clock_hint(b, before_first_position=True)
            self._refuse_bearing(b.vehicle, f"{stamp} predates vehicle {b.vehicle}'s first position "
                                            f"({vs.first_pose_time:.3f} s){hint}")
            return
        if vs.back_since is not None:
            # the telemetry is behind its newest sample: the clock may have restarted, and
            # then this bearing's time means nothing on the track; decided when it resolves
            if len(vs.suspect) >= MAX_EARLY:
                self._refuse_bearing(b.vehicle, f"vehicle {b.vehicle}'s telemetry is behind its newest sample "
                                                f"({MAX_EARLY} bearings waiting)")
                return
            vs.suspect.append((b, unix_time))
            self.counters["bearing.suspect"] += 1
            return
        if b.time > vs.telemetry_time + 1e-9:
            vs.held.append((now, b))
            self.counters["bearing.held"] += 1
            return
        self._stage(vs, b, key)

    def _release_held(self, vs: VehicleState, now: float, force: bool = False) -> None:
        if not vs.held or not vs.telemetry:   # no live telemetry yet: nothing to attach a pose to
            return
        keep = []
        # a vehicle's telemetry comes every `period` s (its own clock): a bearing may lead the
        # newest sample by up to that and wait up to twice it for the next; nothing is judged
        # while the service is behind on its input (the releasing sample may be queued), nor
        # while a frame of the vehicle's that arrived before the wait ended is still undecoded
        # on its link's thread (it may be that sample)
        period = vs.telemetry_period() or UNKNOWN_TELEMETRY_PERIOD
        wait, allowed = max(HOLD_TIMEOUT, 2.0 * period), _reach(vs)
        for wall, b in sorted(vs.held, key=lambda wb: wb[1].time):
            if b.time <= vs.telemetry_time + 1e-9 or force:
                self._stage(vs, b)
            elif now - wall > wait and not self.input_behind and not self.waits.undecoded_before(vs, wall + wait, now):
                # still ahead of the telemetry: staged, it would put the vehicle's newest pose
                # (the association point of every sensor of the vehicle) at a time no sample
                # has reached, so its other bearings would go onto that stale pose or be refused
                # as out of order; only a lead within a telemetry period (+ HOLD_LEAD of jitter)
                lead = b.time - vs.telemetry_time
                if lead > allowed:
                    self.counters["bearing.ahead_of_telemetry"] += 1
                    self._refuse_bearing(b.vehicle,
                        f"{_who(b)}: timestamp still "
                        f"{_seconds(lead)} s ahead of its telemetry after {_seconds(wait)} s "
                        f"(> {_seconds(allowed)} s, its telemetry period + {HOLD_LEAD} s): refused")
                else:
                    self._stage(vs, b)
            else:
                keep.append((wall, b))
        vs.held = keep

    def _stage(self, vs: VehicleState, b: Bearing, key: tuple | None = None) -> None:
        """Accept a checked bearing: associate it with a pose and stage its journal events
        (odometry step if the vehicle moved, then the bearing); :meth:`flush` makes them
        durable in one transaction and only then applies them. ``key``: its
        :func:`bearing_key`, if the caller has it. The sigma it is used with covers where it
        was placed (:meth:`_placed_sigma`); one whose placement nothing bounds within what
        a bearing can tell is refused instead."""
        late = self._late_pose(vs, b)
        placed = self._placed_sigma(vs, b, late)
        if placed is None:
            return
        sigma, raised_for = placed
        v = vs.vehicle
        vs.bearings_refused, vs.bearing_refusal = 0, ""
        if late is not None:
            k = late[0]
        else:
            belief = vs.belief_at(b.time) or vs.belief
            last = vs.belief
            d = (belief[0] - last[0], belief[1] - last[1])
            # below 0.1 % of a step the vehicle has not moved: a sub-micron odometry factor
            # makes the graph indeterminate (GTSAM), so the bearing joins the last pose
            if math.hypot(*d) > MIN_MOVE * max(self._step(), 1e-9):
                ev = {"vehicle": v, "displacement": list(d), "heading": math.atan2(d[1], d[0]), "time": b.time,
                      "belief": list(belief)}
                self._staged.append(("odometry", v, ev))
                vs.add_pose(b.time, belief)
            k = len(vs.pose_times) - 1
        completes = vs.completes_step(b.time)
        if completes:
            vs.phase = Phase.COMPLETING
        ev = {"vehicle": v, "pose_index": k, "azimuth": b.azimuth, "azimuth_raw": b.azimuth, "frame": b.frame,
              "sigma": sigma, "sigma_reported": b.sigma, "time": b.time, "seq": b.seq, "sensor": b.sensor,
              "completes_step": completes}
        if raised_for is not None:
            ev["placement"] = raised_for   # m: the bound its sigma was raised for
        self._staged.append(("bearing", v, ev))
        vs.remember(key or bearing_key(b.sensor, b.seq, b.time, b.azimuth), b.azimuth, b.time,
                    self.config.reorder_window)
        vs.last_bearing_time = max(vs.last_bearing_time, b.time)

    def _late_pose(self, vs: VehicleState, b: Bearing) -> tuple[int, float, float] | None:
        """For a late bearing (older than the vehicle's newest pose, within the reorder
        window): the pose it goes onto, the existing one nearest its time (the graph's poses
        are a chain in time: none is inserted), that pose's time, and its distance (m) from
        where the vehicle was at the bearing's time (:meth:`VehicleState.belief_at`; infinite
        when nothing tells: no belief kept of that pose, no position known). None for one at
        or after the newest pose (a pose of its own, where it was taken)."""
        if b.time >= vs.pose_times[-1] - 1e-9:
            return None
        k, pk = vs.pose_near(b.time)
        tk = float(vs.pose_times[k])
        at = vs.belief_at(b.time)
        if pk is None or at is None:   # nothing tells how far: not as if where it was taken
            return k, tk, math.inf
        return k, tk, math.hypot(pk[0] - at[0], pk[1] - at[1])

    def _placed_sigma(self, vs: VehicleState, b: Bearing, late: tuple[int, float, float] | None
                      ) -> tuple[float, float | None] | None:
        """(rad: the sigma ``b`` is used with, m: the placement bound it was raised for, None
        if it was not), or None when it is refused. Where a bearing is
        placed is off from where it was taken by at most :meth:`_placement` m: the position
        interpolated between the telemetry samples around its time is within
        :func:`interpolation_error` of the vehicle's (given ``max_acceleration``), in the
        vehicle's own cadence as across a gap of it (samples lost, a restart), and a late one
        goes onto an existing pose, farther off by that pose's distance from there. Within
        the arrival tolerance (where the service holds a vehicle to be at a target) it keeps
        its sigma. Beyond, once the source has a range, the placement's error is added to
        its own in quadrature (:func:`placed_sigma`: std asin(bound / least range) / sqrt(3),
        the least range the estimate allows: :meth:`_least_range`), and that is the sigma it
        is used with (journaled: a replay uses the same), up to PLACEMENT_SIGMA_MAX; without a
        range of the source yet, or past that, it is refused: its pose is not known well
        enough for it to tell anything (counted: ``bearing.in_telemetry_gap``, said by
        health, for one in a gap; ``bearing.late_off_pose`` for a late one;
        ``bearing.off_its_samples`` in the vehicle's cadence or past its newest sample; a
        placed one in a gap counts ``bearing.gap_bridged``, one with its sigma raised
        ``bearing.sigma_for_placement``)."""
        sigma = self._sigma(b)
        bound, gap = self._placement(vs, b, late)
        at = vs.belief_at(b.time)
        least = None if at is None else self._least_range(at)
        # bridged: placed across a gap the vehicle moved across (one it stood still across is no gap to it)
        bridged = gap is not None and gap[2] > self._tolerance()
        if bound <= self._tolerance():
            if bridged:
                self.counters["bearing.gap_bridged"] += 1
            return sigma, None
        placed = placed_sigma(sigma, bound, least)
        if placed <= PLACEMENT_SIGMA_MAX:
            self.counters["bearing.sigma_for_placement"] += 1
            if bridged:
                self.counters["bearing.gap_bridged"] += 1
            return placed, bound
        self._refuse_placement(vs, b, late, gap, bound, least)
        return None

    def _placement(self, vs: VehicleState, b: Bearing, late: tuple[int, float, float] | None
                   ) -> tuple[float, tuple[float, float, float] | None]:
        """m: how far the pose ``b`` goes onto may be from where the vehicle was at its time,
        and, when its time falls in a gap of the vehicle's telemetry, the gap (t0 s, t1 s, m
        the vehicle moved across it). A gap: the sample before it is older than a telemetry
        period (+ HOLD_LEAD: :func:`_reach`, what a bearing may lead the sample it goes onto
        by), or is a restart's :attr:`VehicleState.anchors`, and a later one has come: the
        samples between were lost on the way (a radio link's losses, a stall past Zenoh's
        lease through a bridge that caches nothing, the service's own restart) and never
        come. Between two samples the vehicle moved no farther than its arrival tolerance
        across, it is where the service holds it to be (a parked rover's EKF jitter): no
        interpolation error, however long the gap. A bearing at the newest sample goes onto it
        as it is; one after it (held past its wait, the next sample lost or late:
        :meth:`_release_held`) goes onto it too, :meth:`_extrapolation` off."""
        back = 0.0 if late is None else late[2]
        before, after = vs.samples_around(b.time)
        if before is not None and after is None and b.time > before[0] + 1e-9:
            return self._extrapolation(vs, b.time - before[0]) + back, None
        if before is None or after is None:   # at the newest sample, or older than all
            return back, None
        (t0, x0, y0), (t1, x1, y1) = before, after
        since, until = b.time - t0, t1 - b.time
        in_gap = any(before is a for a in vs.anchors) or since > _reach(vs)
        moved = math.hypot(x1 - x0, y1 - y0)
        gap = (t0, t1, moved) if in_gap else None
        if moved <= self._tolerance():
            return back, gap
        return interpolation_error(self.config.max_acceleration, since, until) + back, gap

    def _extrapolation(self, vs: VehicleState, lead: float) -> float:
        """m: how far the vehicle may be, ``lead`` s after its newest telemetry sample, from
        that sample. Its mean velocity between the two newest samples (dt s apart) is within
        a dt / 2 of its velocity at the newest, and over the lead it changes by at most
        a lead: |v_mean| lead + a lead (dt + lead) / 2. Infinite with one sample (no speed
        known) or no max_acceleration set. A parked vehicle is not assumed to stay parked:
        a target may have come meanwhile."""
        a = self.config.max_acceleration
        if len(vs.telemetry) < 2 or a <= 0:
            return math.inf
        (t0, x0, y0), (t1, x1, y1) = vs.telemetry[-2], vs.telemetry[-1]
        if t1 <= t0:
            return math.inf
        return math.hypot(x1 - x0, y1 - y0) / (t1 - t0) * lead + 0.5 * a * lead * (t1 - t0 + lead)

    def _refuse_placement(self, vs: VehicleState, b: Bearing, late: tuple[int, float, float] | None,
                          gap: tuple[float, float, float] | None, bound: float, least: float | None) -> None:
        """Refuse ``b``, whose placement (:meth:`_placement`: ``bound`` m) is more than it can
        tell: counted by where it fell (:meth:`_placed_sigma`), its reason said."""
        if least is None:
            tell = f"more than the {self._tolerance():.3g} m its bearing tells (no range of the source yet)"
        elif least <= 0:   # the source may be where it was: no sigma covers an offset there
            tell = (f"more than the {self._tolerance():.3g} m its bearing tells (the estimate allows the source "
                    "where it was: 2 sigma of it reach there)")
        elif least <= bound:   # the source may be within the placement's reach: no azimuth bounded
            tell = (f"more than its bearing can tell at {least:.3g} m (the least range the estimate allows: the "
                    "source may be within that of where it was)")
        else:
            tell = (f"more than its bearing can tell at {least:.3g} m (the least range the estimate allows) with "
                    f"a sigma of at most {PLACEMENT_SIGMA_MAX:.3g} rad")
        who = f"{_who(b)}: timestamp {_seconds(b.time)} s"
        error = bound - (0.0 if late is None else late[2])
        if late is not None and math.isinf(late[2]):
            self.counters["bearing.late_off_pose"] += 1
            self._refuse_bearing(b.vehicle,
                f"{who} came late (its newest pose is at {_seconds(float(vs.pose_times[-1]))} s): nothing tells how "
                f"far the pose nearest its time, at {_seconds(late[1])} s, is from where it was: refused")
            return
        if late is not None and error <= 0.0:   # at a sample, or where the vehicle stood: its pose alone
            self.counters["bearing.late_off_pose"] += 1
            self._refuse_bearing(b.vehicle,
                f"{who} came late (its newest pose is at {_seconds(float(vs.pose_times[-1]))} s): the pose nearest "
                f"its time, at {_seconds(late[1])} s, is {late[2]:.3g} m from where it was, {tell}: refused")
            return
        off = ("no max_acceleration is set" if math.isinf(error) else
               f"between them it may be {error:.3g} m off (max_acceleration {self.config.max_acceleration:g} m/s²)")
        if late is not None:
            off += (f", and the pose at {_seconds(late[1])} s it would go onto (it came late) is {late[2]:.3g} m "
                    "from there")
        before, after = vs.samples_around(b.time)
        if after is None:
            self.counters["bearing.off_its_samples"] += 1
            speed = ("" if math.isinf(error) else
                     f"from there it may be {error:.3g} m off (max_acceleration {self.config.max_acceleration:g} m/s²)")
            self._refuse_bearing(b.vehicle,
                f"{who} is {_seconds(b.time - before[0])} s past its newest telemetry sample ({_seconds(before[0])} s), "
                f"where it would go: {speed or 'no speed or max_acceleration known to bound where it was'}, {tell}: "
                "refused")
            return
        if gap is None:
            self.counters["bearing.late_off_pose" if late is not None else "bearing.off_its_samples"] += 1
            self._refuse_bearing(b.vehicle,
                f"{who} falls between its telemetry samples of {_seconds(before[0])} s and {_seconds(after[0])} s "
                f"({off}, {tell}): refused")
            return
        t0, t1, moved = gap
        self.counters["bearing.in_telemetry_gap"] += 1
        vs.gap_bearings += 1
        vs.gap_wall = self.clock()
        self._refuse_bearing(b.vehicle,
            f"{who} falls in a {_seconds(t1 - t0, 1)} s gap of its telemetry ({_seconds(t0)} s to {_seconds(t1)} s, "
            f"{moved:.3g} m apart; {off}, {tell}): its pose is not known, refused")

    def _least_range(self, at: tuple[float, float]) -> float | None:
        """m: the least range from ``at`` the current estimate allows (the distance to the
        source estimate less 2 sigma of it), None before the source has a range."""
        snap = self.snapshot
        cov = None if snap is None or snap.source is None else snap.known_cov
        if cov is None:
            return None
        spread = 2.0 * float(covariance_criteria(cov)["e"])
        return math.hypot(snap.source[0] - at[0], snap.source[1] - at[1]) - spread

    def _sigma(self, b: Bearing) -> float:
        """rad: the std a bearing is used with: its own, or the floor if larger."""
        floor = self.mission_model.bearing_std if self.config.sigma_floor < 0 else self.config.sigma_floor
        return max(b.sigma, floor)

    def _register(self, vs: VehicleState, t: float, x: float, y: float) -> None:
        ev = {"vehicle": vs.vehicle, "start": [x, y, vs.yaw], "time": t}
        self.journal.append("vehicle", ev, vehicle=vs.vehicle)
        apply_event(self.est, ("vehicle", ev))
        vs.registered = True
        vs.start_poses(t, (x, y), self.history)


def placed_sigma(sigma: float, bound: float, least: float | None) -> float:
    """rad: the std of a bearing of std ``sigma`` (rad) taken up to ``bound`` m from where it is
    placed, ``least`` m (the least range the estimate allows) or more from the source: its own
    noise and the placement's are independent, so their variances add. Off by at most
    ``bound``, its azimuth is off by at most asin(bound / least) (the half-angle the disc of
    radius ``bound`` subtends from the source); an error within +-e of a symmetric unimodal
    law has a std of at most e / sqrt(3) (the uniform's: :func:`uniform_std`, the value the
    mission model gives every bounded error). Infinite when nothing bounds the azimuth: no
    range yet (None), or the source may be within ``bound`` of the vehicle."""
    if least is None or bound >= least:
        return math.inf
    return math.hypot(sigma, uniform_std(math.asin(bound / least)))


def _reach(vs: VehicleState) -> float:
    """s a bearing's time may lead the telemetry sample it goes onto: one telemetry period of
    the vehicle (its own clock) + HOLD_LEAD of jitter."""
    return HOLD_LEAD + (vs.telemetry_period() or UNKNOWN_TELEMETRY_PERIOD)


def _who(b: Bearing) -> str:
    """A bearing as its refusal names it, ``vehicle 1 goniometer seq 17``: a sensor's name
    longer than SHOWN_CHARS or not printable is :func:`shown` (named, not echoed), so the
    reason after it (a conflict, a lead, a placement) is kept whole within REASON_CHARS."""
    name = b.sensor if len(b.sensor) <= SHOWN_CHARS and b.sensor.isprintable() else shown(b.sensor)
    return f"vehicle {b.vehicle} {name} seq {b.seq}"


def _unix_clock_hint(b: Bearing, before_first_position: bool = False) -> str:
    """The end of a refusal of a Unix-stamped bearing for its time: where its stamp fell on the
    vehicle's boot clock, and the usual cause (the sensor's clock off the autopilot's GPS time);
    ``before_first_position``: or, as likely, a bearing taken before the service heard the
    vehicle, from the cache of a sensor started before it (declare_bearing_publisher's)."""
    also = ("taken before the service heard the vehicle (the cache of a sensor started before the "
            "service: nothing places it), or " if before_first_position else "")
    return (f" (mapped through its SYSTEM_TIME to {_seconds(b.time)} s on its boot clock): {also}is the "
            f"clock of sensor {shown(b.sensor)} synchronised with the autopilot's GPS time?")


def _seconds(t: float, decimals: int = 3) -> str:
    """A time for a one-line reason: fixed decimals, or 3 significant digits when huge (1e300 s)."""
    return f"{t:.{decimals}f}" if abs(t) < 1e12 else f"{t:.3g}"
