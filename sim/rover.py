"""The SITL rover's motion: legs in simulated time, belief and truth, the bearings it takes.

Frames: LOCAL_NED plane, x north, y east, m; headings rad from +x toward +y. Time:
simulated time in integer microseconds (:attr:`RoverMotion.time_us`, never goes back);
bearings and truth records are stamped with the time in s their caller gives.

A leg drives from the believed position to a believed target at a given speed. Its
noise (MotionNoise.sample: step length and heading) is drawn once, when the leg starts,
so the true end of every leg depends only on the seed and the sequence of targets. The
*belief* (the integration of the commanded motion, what the odometry says) and the
*truth* (the noisy motion) are interpolated along the leg and are the leg's two ends on
arrival. Bearings (goniometer, optionally a camera frame) are taken at the true pose and
go to the bearing, camera and truth sinks; the truth goes only to the truth sinks.

The rover steers by its compass (:class:`~robustloc.sim.sensors.Compass`, the scenario's
``compass_bias_deg``): a leg commanded along alpha truly goes along ``alpha - b`` plus its
noise, and the believed heading (what ATTITUDE reports) is what the compass reads, so with a
bias the belief is the truth turned by ``b`` about the start. The scenario's other unmodelled
errors (``Scenario.model_errors``) but the bearing lag apply too: the goniometer's
(:class:`~robustloc.sim.sensors.SensorErrors`), each leg's true length ``1 +
step_scale_error`` times the commanded one, and a compass bias growing by
``heading_drift_deg`` a leg (leg n's is ``compass_bias_deg + n heading_drift_deg``).

No MAVLink here: :class:`robustloc.sim.protocol.Rover` adds ArduPilot's behaviour and
decides when legs start and stop and when bearings are taken.
"""

from __future__ import annotations

import enum
import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustloc.errors import InputError
from robustloc.graphs.models import BearingNoise, MotionNoise, wrap_angle
from robustloc.sim.scenarios import Scenario
from robustloc.sim.sensors import (BearingReading, CameraSensor, Compass, Goniometer, SensorErrors, fleet_seed,
                                  noise_streams)

logger = logging.getLogger(__name__)

_NUMBER = {"type": "number"}
_XY = {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2}
#: JSON Schema of one record on ``<prefix>/sim/truth`` (:meth:`RoverMotion.publish_truth`);
#: ``bearing`` and ``camera`` appear on the records of a bearing taken
TRUTH_SCHEMA = {
    "title": "Truth",
    "description": "Ground truth of one SITL event, for evaluation only (the service never reads it). "
                   "World frame: x north, y east, m; angles rad from +x toward +y.",
    "type": "object",
    "properties": {
        "vehicle": {"type": "integer"}, "time": _NUMBER, "event": {"type": "string"}, "leg": {"type": "integer"},
        "x": _NUMBER, "y": _NUMBER, "heading": _NUMBER,
        "believed": {"type": "array", "items": _NUMBER, "minItems": 3, "maxItems": 3},
        "source": _XY, "scenario": {"type": "string"},
        "bearing": {"type": "object", "required": ["measured", "true", "frame", "seq"],
                    "properties": {"measured": _NUMBER, "true": _NUMBER, "frame": {"type": "string"},
                                   "seq": {"type": "integer"}}},
        "camera": {"type": "object", "required": ["shown", "true", "seq"],
                   "properties": {"shown": _NUMBER, "true": _NUMBER, "seq": {"type": "integer"}}},
    },
    "required": ["vehicle", "time", "event", "leg", "x", "y", "heading", "believed", "source", "scenario"],
}


class LegKind(enum.Enum):
    """Why a leg is driven (it chooses the speed parameter)."""

    GUIDED = "guided"   # a guided position target
    RTL = "rtl"         # return to launch (home)
    AUTO = "auto"       # a waypoint of the uploaded flight plan


@dataclass
class Leg:
    """One commanded motion: believed start -> believed end, and the true (noisy) counterpart."""

    belief_start: np.ndarray
    belief_end: np.ndarray
    true_start: np.ndarray
    true_end: np.ndarray
    belief_heading: float
    true_heading: float
    start_us: int
    duration_us: int
    kind: LegKind
    index: int


class RoverMotion:
    """The moving body: believed and true pose, the current leg, the sensors and the sinks.

    With a fleet's scenario (``Scenario.vehicles``) vehicle N starts at the N-th start
    (:attr:`scenario` is then ``scenario.for_vehicle(N)``); a one-robot scenario starts
    every vehicle at its ``start``.

    ``seed`` seeds one :class:`numpy.random.SeedSequence` whose children feed the motion
    noise, the goniometer and the camera separately (:func:`noise_streams`), so
    stationary bearings never shift the motion noise; a fleet's vehicle N > 1 seeds
    ``[seed, 0, N]`` (:func:`fleet_seed`), so the rovers of one fleet do not share noise. ``camera``: None, True (the default
    camera model) or a camera model. Sinks are user code: one that raises is logged and
    counted in :attr:`sink_errors`, and the rover goes on.
    """

    def __init__(self, scenario: Scenario, *, vehicle: int = 1, seed: int | None = None, camera: Any = None) -> None:
        if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= 255:
            raise InputError(f"vehicle must be a MAVLink system id in 1..255, got {vehicle!r}")
        fleet = scenario.n_vehicles > 1
        if fleet:   # a fleet's scenario: this vehicle's start (ConfigError beyond the fleet)
            scenario = scenario.for_vehicle(vehicle)
        self.scenario = scenario
        self.vehicle = vehicle
        #: the seed that reruns this rover (``--seed``): the one given, else fresh entropy
        self.seed = np.random.SeedSequence().entropy if seed is None else seed
        # a fleet's vehicles draw independent noise (vehicle 1 the one-robot stream)
        self.seed_sequence = fleet_seed(self.seed, vehicle) if fleet else np.random.SeedSequence(self.seed)
        self._motion_rng, gonio_rng, camera_rng = noise_streams(self.seed_sequence)
        #: the heading reference it steers by and its goniometer turns world-frame readings by
        self.compass = Compass(scenario.compass_biases[0])
        errors = SensorErrors.of(scenario)     # unmodelled bearing errors (none by default)
        self.goniometer = Goniometer(scenario.source, scenario.sensor_frame, gonio_rng, self.compass, errors)
        self.camera: CameraSensor | None = None
        if camera is not None:
            self.camera = CameraSensor(scenario.source, scenario.sensor_frame, camera_rng,
                                       model=None if camera is True else camera, compass=self.compass, errors=errors)
        self.bearing_sinks: list[Callable[[BearingReading], None]] = []
        self.camera_sinks: list[Callable[[BearingReading, bytes], None]] = []
        self.truth_sinks: list[Callable[[bytes], None]] = []
        self.sink_errors = 0

        self.time_us = 0
        self.belief = scenario.start_array.copy()
        self.belief_heading = self.compass.reads(wrap_angle(scenario.start_heading))
        self.true_pos = scenario.start_array.copy()
        self.true_heading = wrap_angle(scenario.start_heading)
        self.velocity = np.zeros(2)
        self.leg: Leg | None = None
        self.legs_started = 0
        self.legs_completed = 0

    # --- legs --------------------------------------------------------------------------

    def start_leg(self, target: np.ndarray, kind: LegKind, speed: float, noise: MotionNoise) -> Leg:
        """Drive from the believed position to ``target`` (m, believed frame) at ``speed``
        (m/s; 0: a leg of zero duration). The current leg, if any, is cut without a
        report; the leg's noise is drawn now."""
        self.stop_leg()
        d = target - self.belief
        length = float(math.hypot(d[0], d[1]))
        heading = float(math.atan2(d[1], d[0])) if length > 0 else self.belief_heading
        true_len, true_heading = noise.sample(self._motion_rng, heading, length)  # always two draws
        if self.scenario.heading_drift_deg:       # a drifting compass: its bias of this leg
            self._set_compass(Compass(self.scenario.compass_biases[0]
                                      + (self.legs_started + 1) * math.radians(self.scenario.heading_drift_deg)))
        true_heading = self.compass.steers(true_heading)      # it steers by its compass
        true_len *= 1.0 + self.scenario.step_scale_error       # an unmodelled odometry scale error (0: none)
        true_end = self.true_pos + true_len * np.array([math.cos(true_heading), math.sin(true_heading)])
        duration_us = int(round(length / speed * 1e6)) if speed > 0 else 0
        self.legs_started += 1
        self.leg = Leg(belief_start=self.belief.copy(), belief_end=np.array(target, dtype=float),
                       true_start=self.true_pos.copy(), true_end=true_end, belief_heading=wrap_angle(heading),
                       true_heading=wrap_angle(true_heading), start_us=self.time_us, duration_us=duration_us,
                       kind=kind, index=self.legs_started)
        if length > 0:
            self.belief_heading = wrap_angle(heading)
            self.true_heading = wrap_angle(true_heading)
            self.velocity = d / length * speed if speed > 0 else np.zeros(2)
        logger.debug("leg %d: %s -> %s, %.4f m, %.3f s", self.legs_started, self.belief, target, length,
                     duration_us / 1e6)
        return self.leg

    def _set_compass(self, compass: Compass) -> None:
        """The heading reference from now on, the goniometer's and the camera's too."""
        self.compass = self.goniometer.compass = compass
        if self.camera is not None:
            self.camera.goniometer.compass = compass

    def stop_leg(self) -> Leg | None:
        """Stop where we are: the current leg (returned; None if there was none) is cut at
        the current point."""
        leg, self.leg = self.leg, None
        self.velocity = np.zeros(2)
        return leg

    def move(self, dt_us: int, *, driving: bool) -> bool:
        """Advance simulated time by ``dt_us`` (us); while ``driving``, along the current
        leg. True when this step reached the leg's end (the leg is then finished)."""
        self.time_us += int(dt_us)
        leg = self.leg
        if leg is None or not driving:
            return False
        elapsed = self.time_us - leg.start_us
        if elapsed >= leg.duration_us:
            self.finish_leg()
            return True
        f = elapsed / leg.duration_us
        self.belief = leg.belief_start + f * (leg.belief_end - leg.belief_start)
        self.true_pos = leg.true_start + f * (leg.true_end - leg.true_start)
        return False

    def finish_leg(self) -> None:
        """End the current leg at its end: believed and true pose are the leg's ends, at rest.
        The arrival time is the tick at which the leg's duration elapsed."""
        leg = self.leg
        assert leg is not None  # internal invariant, only called with a leg
        self.belief = leg.belief_end.copy()
        self.true_pos = leg.true_end.copy()
        self.belief_heading = leg.belief_heading
        self.true_heading = leg.true_heading
        self.velocity = np.zeros(2)
        self.leg = None
        self.legs_completed += 1

    # --- sensors and sinks ---------------------------------------------------------------

    def take_bearing(self, event: str, time_s: float, noise: BearingNoise) -> None:
        """One goniometer reading with error model ``noise`` at the true pose, stamped
        ``time_s`` (s), to the bearing sinks; a camera frame of the same moment to the
        camera sinks (with a camera and camera sinks); then the truth record ``event``."""
        reading = self.goniometer.measure(self.vehicle, time_s, self.true_pos, self.true_heading, noise)
        for sink in list(self.bearing_sinks):
            self._call_sink(sink, reading)
        extra: dict[str, Any] = {"bearing": {"measured": reading.azimuth, "true": reading.true_azimuth,
                                             "frame": reading.frame, "seq": reading.seq}}
        if self.camera is not None and self.camera_sinks:
            try:
                shot, payload = self.camera.capture(self.vehicle, time_s, self.true_pos, self.true_heading, noise,
                                                    reported_heading=self.belief_heading)
            except Exception:  # the renderer is foreign code: a failed frame must not stop the vehicle
                self.sink_errors += 1
                logger.exception("camera frame failed")
            else:
                for sink in list(self.camera_sinks):
                    self._call_sink(sink, shot, payload)
                extra["camera"] = {"shown": shot.azimuth, "true": shot.true_azimuth, "seq": shot.seq}
        self.publish_truth(event, time_s, **extra)

    def publish_truth(self, event: str, time_s: float, **extra: Any) -> None:
        """One compact JSON truth record (sorted keys) of ``event`` at ``time_s`` (s) to the truth sinks."""
        if not self.truth_sinks:
            return
        record = {
            "vehicle": self.vehicle, "time": time_s, "event": event, "leg": self.legs_completed,
            "x": float(self.true_pos[0]), "y": float(self.true_pos[1]), "heading": float(self.true_heading),
            "believed": [float(self.belief[0]), float(self.belief[1]), float(self.belief_heading)],
            "source": [float(v) for v in self.scenario.source], "scenario": self.scenario.name,
        }
        record.update(extra)
        payload = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
        for sink in list(self.truth_sinks):
            self._call_sink(sink, payload)

    def _call_sink(self, sink: Callable[..., None], *args: Any) -> None:
        """Sinks are user code (publishers, test queues): one failing must not stop the vehicle."""
        try:
            sink(*args)
        except Exception:  # boundary with foreign code: log with traceback, count, go on
            self.sink_errors += 1
            logger.exception("sensor/truth sink %r failed", sink)
