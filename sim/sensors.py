"""Simulated sensors of the SITL rover: goniometer and camera.

Both look at the *true* geometry (true position and heading of the robot, true
source), never at the rover's dead-reckoned belief. Frames (DESIGN §2): world =
LOCAL_NED plane, x north, y east, metres; angles in rad from +x toward +y.

The goniometer is the paper's sensor (Massein et al. 2016 §3.3): azimuth of the
source with an error drawn from the mission's :class:`~robustloc.graphs.models.BearingNoise`
(the paper's: bounded uniform, ``e ~ U(-b, b)``), ``m = atan2(s - u) + e``, reported with
the model's ``sigma`` (b / sqrt(3) for the paper's). In ``body`` frame the robot's true
heading is subtracted: ``m = atan2(s - u) - theta + e``. It is the one goniometer of
sim/: the SITL rover and the comparison's runner both measure with it.

The :class:`Compass` is the vehicle's heading reference, with the scenario's fixed,
unmodelled bias ``b`` (``compass_bias_deg``; the estimator is never told): it reads
``theta + b``, the rover steers by it (commanded alpha: true heading ``alpha - b``, so the
dead-reckoned path is the true one turned by ``b`` about the start), and a world-frame
goniometer turns its body-frame reading by it (``m = atan2(s - u) + b + e``). A body-frame
bearing is unbiased; it meets the bias through the heading the estimator gives its pose.

:class:`SensorErrors` are a scenario's unmodelled bearing errors (truth: a true error std
other than the model's, a fixed offset, outliers in bursts); the goniometer draws with them and
reports the model's sigma, as a sensor whose data sheet is wrong would.

Every draw comes from the generator handed in, one draw per reading, so a seeded run
is reproducible whatever the wall-clock timing.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from robustloc.bridges.camera import Equirectangular360
from robustloc.bridges.messages import MIN_SIGMA, Bearing
from robustloc.errors import InputError
from robustloc.graphs.models import BearingNoise, azimuth, wrap_angle

logger = logging.getLogger(__name__)

FRAMES = ("world", "body")


@dataclass(frozen=True)
class Compass:
    """A vehicle's heading reference: it reads the true heading plus ``bias`` (rad, fixed for
    the run; truth, the estimator never knows it). Bias 0 (the default) leaves every angle
    as it is, bit for bit."""

    bias: float = 0.0

    def reads(self, true_heading: float) -> float:
        """The heading the compass shows at ``true_heading`` (rad): ``wrap(theta + b)``."""
        return wrap_angle(true_heading + self.bias) if self.bias else true_heading

    def steers(self, heading: float) -> float:
        """The true heading (rad) at which the compass reads ``heading``: where a vehicle that
        steers by it to ``heading`` goes, ``wrap(heading - b)``."""
        return wrap_angle(heading - self.bias) if self.bias else heading


@dataclass(frozen=True)
class SensorErrors:
    """A goniometer's errors the mission model does not have (truth, the estimator never knows):
    its error drawn with ``noise_scale`` x the model's std, every reading offset by ``bias``
    (rad, in the reading's frame), and each outlier of the model's ``outlier_rate`` the start of
    ``burst`` consecutive outliers (bursts start at ``outlier_rate / burst`` a reading, none
    while one lasts, so a little under ``outlier_rate`` of the readings are outliers). The
    defaults are none: every reading as the model's, bit for bit."""

    noise_scale: float = 1.0
    bias: float = 0.0
    burst: int = 1

    @classmethod
    def of(cls, scenario) -> "SensorErrors":
        """A scenario's (``sim.scenarios.Scenario``: bearing_noise_scale, bearing_bias_deg, outlier_burst)."""
        return cls(scenario.bearing_noise_scale, math.radians(scenario.bearing_bias_deg), scenario.outlier_burst)


@dataclass(frozen=True)
class BearingReading(Bearing):
    """One goniometer reading: the wire's :class:`~robustloc.bridges.messages.Bearing`
    (validated the same way; ``time`` on the simulated clock of LOCAL_POSITION_NED) plus
    ``true_azimuth``, the error-free value in the same frame (truth, for evaluation only:
    it is not in :meth:`to_dict`, so never on the wire)."""

    true_azimuth: float = math.nan

    def to_message(self) -> Bearing:
        """The wire message, without the truth."""
        return Bearing.from_dict(self.to_dict())


def noise_streams(seed) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """(motion, bearing, spare) generators of one simulated vehicle: the children of
    ``SeedSequence(seed)`` (``seed``: an int, a sequence of ints such as ``[seed, run]``,
    or None for fresh entropy). The SITL rover and the comparison's runner both draw from
    these, so a rover seeded ``[seed, run]`` meets the noise of comparison run ``run``;
    the spare stream feeds the rover's camera or a comparison strategy's own draws."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    motion, bearing, spare = (np.random.default_rng(c) for c in ss.spawn(3))
    return motion, bearing, spare


def fleet_seed(seed, vehicle: int) -> np.random.SeedSequence:
    """The seed sequence of vehicle ``vehicle`` of a fleet seeded ``seed``: ``SeedSequence(seed)``
    for vehicle 1, ``SeedSequence([*seed, vehicle])`` for the others, an int S read as
    ``[S, 0]`` (numpy gives ``S`` and ``[S, 0]`` the same streams). A fleet's vehicles so draw
    independent noise, and vehicle v of a SITL fleet seeded S, or ``[S, run]``, meets the noise
    of the comparison's vehicle v in run 0, or ``run`` (:func:`noise_streams`). ``seed`` None:
    fresh entropy for each vehicle."""
    if seed is None or vehicle == 1:
        return np.random.SeedSequence(seed)
    base = [int(seed), 0] if isinstance(seed, (int, np.integer)) else [int(c) for c in seed]
    return np.random.SeedSequence([*base, int(vehicle)])


class Goniometer:
    """Bearing sensor with the mission's bearing error (paper: uniform +-10 deg).

    ``source``: true source position (m, world); ``frame``: ``"world"`` (azimuth) or
    ``"body"`` (bearing relative to the robot's heading); ``rng``: the only source of
    randomness (:meth:`BearingNoise.sample` draws per reading); ``compass``: the vehicle's
    heading reference, by which a world-frame reading is turned from the body frame (its
    bias is in the reading, not in ``true_azimuth``); ``errors``: its unmodelled errors
    (:class:`SensorErrors`; none by default). ``compass`` may be replaced between readings
    (a drifting compass).
    """

    def __init__(self, source, frame: str, rng: np.random.Generator, compass: Compass = Compass(),
                 errors: SensorErrors = SensorErrors()) -> None:
        if frame not in FRAMES:
            raise InputError(f"goniometer frame must be one of {FRAMES}, got {frame!r}")
        self.source = np.asarray(source, dtype=float)
        self.frame = frame
        self.compass = compass
        self.errors = errors
        self._rng = rng
        self._seq = 0
        self._burst_left = 0          # outliers still to come in the current burst

    def true_bearing(self, position, heading: float) -> float:
        """Error-free reading at the true pose (rad, in ``self.frame``)."""
        m = azimuth(self.source, position)
        return wrap_angle(m - heading) if self.frame == "body" else wrap_angle(m)

    def measure(self, vehicle: int, time: float, position, heading: float, noise: BearingNoise) -> BearingReading:
        """One reading at true ``position`` (m) / ``heading`` (rad) with error model ``noise``."""
        if not isinstance(noise, BearingNoise):
            raise InputError(f"goniometer noise must be a BearingNoise, got {noise!r}")
        truth = self.true_bearing(position, heading)
        err = self._error(noise)
        # world frame: the body-frame angle (truth - heading) turned by the compass's heading
        shown = truth if self.frame == "body" else self.compass.reads(truth)
        # the wire demands sigma > 0: an error-free sensor (bound 0) reports a tiny sigma
        reading = BearingReading(vehicle=vehicle, time=float(time), azimuth=wrap_angle(shown + err),
                                 frame=self.frame, sigma=max(noise.std, MIN_SIGMA), true_azimuth=truth,
                                 seq=self._seq)
        self._seq += 1
        return reading

    def _error(self, noise: BearingNoise) -> float:
        """One error draw (rad) of the world's error: ``noise`` with :attr:`errors` applied, in
        as many draws as ``noise.sample`` makes (so a seeded stream stays aligned)."""
        x = self.errors
        drawn = noise if x.noise_scale == 1.0 else replace(noise, std=noise.std * x.noise_scale)
        if x.burst > 1 and drawn.outlier_rate > 0.0:
            err = replace(drawn, outlier_rate=0.0).sample(self._rng)       # then the coin and the wrong value
            coin, wrong = float(self._rng.random()), float(self._rng.uniform(-math.pi, math.pi))
            if self._burst_left == 0 and coin < drawn.outlier_rate / x.burst:
                self._burst_left = x.burst
            if self._burst_left > 0:
                self._burst_left -= 1
                err = wrong
        else:
            err = drawn.sample(self._rng)
        return err + x.bias if x.bias else err


class CameraSensor:
    """Renders frames of the source (:func:`robustloc.sim.render.render_frame`) from the true geometry.

    The picture shows the source at the true bearing plus the scenario's
    bearing error (the vision bridge measures it back), in the scenario's
    frame: ``body`` (azimuth 0 = the robot's heading) or ``world`` (a north-up
    panorama). ``model``: a camera model of :mod:`robustloc.bridges.camera`
    (``Equirectangular360()`` by default). The header's ``heading`` is the robot's
    believed heading (what it would report), rad, world frame. ``compass``: as the
    :class:`Goniometer`'s (a north-up panorama is turned by its heading); ``errors`` too.
    """

    def __init__(self, source, frame: str, rng: np.random.Generator, model: Any = None,
                 compass: Compass = Compass(), errors: SensorErrors = SensorErrors()) -> None:
        # OpenCV's modules only once a camera is made: the goniometer, and so the comparison, needs none
        from robustloc.bridges.frames import FrameMeta, encode_frame
        from robustloc.sim.render import render_frame

        self._frame_meta, self._encode, self._render = FrameMeta, encode_frame, render_frame
        self.model = model if model is not None else Equirectangular360()
        self.goniometer = Goniometer(source, frame, rng, compass, errors)
        self._rng = rng

    def capture(self, vehicle: int, time: float, position, heading: float, noise: BearingNoise,
                reported_heading: float | None = None) -> tuple[BearingReading, bytes]:
        """(the reading the picture shows, encoded frame bytes) at the true pose."""
        reading = self.goniometer.measure(vehicle, time, position, heading, noise)
        image = self._render(reading.azimuth, self.model, self._rng)
        meta = self._frame_meta(time=float(time), vehicle=vehicle, camera=self.model, frame=reading.frame,
                                heading=None if reported_heading is None else float(reported_heading), seq=reading.seq)
        return reading, self._encode(image, meta)
