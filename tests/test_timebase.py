"""A bearing's time base: the vehicle's boot clock, or Unix time mapped through its SYSTEM_TIME."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, open_zenoh_pair, wait_until, zenoh_config

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing, MessageError
from robustloc.bridges.zenoh_session import declare_bearing_publisher
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = PRESETS["paper-2016"]
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "bearing_publisher.py"


@pytest.mark.slow
def test_an_external_unix_stamped_sensor_completes_a_mission(tmp_path):
    """The shipped example publisher, a separate process, stamps each bearing with its Unix
    time; the realtime SITL sends SYSTEM_TIME as ArduPilot does; every bearing is tied to the
    pose where it was taken (its mapped time falls at that arrival, before the next leg)."""
    steps = 6
    pair = open_zenoh_pair()
    # the simulator listens too: the sensor (no listener of its own) reads its truth there
    sim_endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim_session = zenoh.open(zenoh_config(listen=(sim_endpoint,), connect=(pair.endpoint,)))
    truth: list[dict] = []
    config = ServiceConfig(vehicles=(1,), max_steps=steps, candidates=72, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=21, lockstep=False, goniometer=False), session=sim_session)
    sitl.add_truth_sink(lambda p: truth.append(__import__("json").loads(p)))
    sensor = subprocess.Popen([sys.executable, str(EXAMPLE), "--connect", pair.endpoint, "--connect", sim_endpoint,
                               "--from-sim-truth", "--sigma", str(PAPER.bearing_std), "--count", str(steps + 1)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        # connected (b, the simulator's session, the sensor) before the vehicle arms and looks
        assert wait_until(lambda: len(list(pair.a.info.peers_zid())) >= 3, 60), "the sensor did not connect"
        with Service(config, session=pair.a) as svc, sitl:
            assert svc.wait(timeout=90), sensor.stderr.read1().decode() if sensor.poll() is not None else "timeout"
            state = svc.core.state()
        assert sensor.wait(timeout=20) == 0
    finally:
        if sensor.poll() is None:
            sensor.kill()
        sim_session.close()
        pair.b.close()
        pair.a.close()
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: steps}
    assert state["counters"].get("rejected.bearing", 0) == 0
    with Journal(config.journal) as j:
        bearings = [e.payload for e in j.events(("bearing",))]
    looks = [r["time"] for r in truth if r["event"] in ("armed", "arrival")]
    assert len(bearings) == len(looks) == steps + 1
    for b, t in zip(bearings, looks):
        # taken just after the rover stopped there (the sensor's latency), on the boot clock
        assert 0.0 <= b["time"] - t < 0.5, (b["time"], t)
    assert [b["completes_step"] for b in bearings] == [False] + [True] * steps
    # one pose per look: the start, then each arrival
    assert [b["pose_index"] for b in bearings] == list(range(steps + 1))


@contextlib.contextmanager
def sim_and_example_sensor(pair, *sensor_args: str):
    """`robustloc sim --no-goniometer` (a process, listening as well as connected to
    ``pair.a``'s endpoint) and `bearing_publisher.py --from-sim-truth` connected to both, each
    started once the one before is connected (else the truth of the arming look may go by);
    yields the sensor's process; both ended at the exit."""
    sim_endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = subprocess.Popen([sys.executable, "-m", "robustloc", "sim", "--no-goniometer", "--realtime", "--seed", "5",
                            "--zenoh-listen", sim_endpoint, "--zenoh-connect", pair.endpoint],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    sensor = None
    try:
        assert wait_until(lambda: len(list(pair.a.info.peers_zid())) >= 2, 60), "the simulator did not connect"
        sensor = subprocess.Popen([sys.executable, str(EXAMPLE), "--connect", pair.endpoint, "--connect", sim_endpoint,
                                   "--from-sim-truth", "--sigma", str(PAPER.bearing_std), *sensor_args],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        assert wait_until(lambda: len(list(pair.a.info.peers_zid())) >= 3, 60), "the sensor did not connect"
        yield sensor
    finally:
        for p in (sensor, sim):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:   # killed, not left running beside the next tests
                    p.kill()
                    p.wait(timeout=20)
                    pytest.fail(f"{p.args[1:4]} not stopped 20 s after SIGTERM: "
                                f"{p.stderr.read().decode(errors='replace')[-2000:]}")


@pytest.mark.slow
def test_the_example_sensor_against_robustloc_sim_is_the_only_sensor(tmp_path):
    """As the example's docstring runs it: `robustloc sim --no-goniometer` (a process, listening
    as well as connected to the service) and `bearing_publisher.py --from-sim-truth` connected
    to both: every bearing journaled is the example's, one a look."""
    steps = 4
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=steps, candidates=72, journal=str(tmp_path / "j.db"))
    try:
        with sim_and_example_sensor(pair, "--count", str(steps + 1)) as sensor:
            with Service(config, session=pair.a) as svc:
                assert svc.wait(timeout=90), "mission did not complete"
            assert sensor.wait(timeout=20) == 0
    finally:
        pair.b.close()
        pair.a.close()
    with Journal(config.journal) as j:
        sensors = [e.payload["sensor"] for e in j.events(("bearing",))]
    assert sensors == ["example"] * (steps + 1)


def _bearing(t: float, clock: str = "boot") -> bytes:
    return Bearing(vehicle=1, time=t, azimuth=1.0, frame="world", sigma=0.1, clock=clock).to_bytes()


def test_a_unix_bearing_waits_for_system_time_then_maps_and_a_boot_bearing_in_unix_says_why(tmp_path):
    from test_policy import Outputs, _mav, _wire

    from robustloc.service.core import ServiceCore

    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    journal = Journal(config.journal)
    try:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
        mav = _mav(1)
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(2000, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
        unix = 1.8e9
        core.handle_bearing_payload(1, _bearing(unix + 2.0, "unix"), 10.0)   # no SYSTEM_TIME yet: waits
        assert core.counters["bearing.awaiting_system_time"] == 1 and not core._staged
        core.handle_mavlink(1, _wire(mav, mav.system_time_encode(int((unix + 2.0) * 1e6), 2000)), 10.0)
        # mapped to 2.001 s (at or just after its true time): held until the telemetry passes it
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(2100, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
        assert [ev["time"] for kind, _v, ev in core._staged if kind == "bearing"] == [pytest.approx(2.001)]
        # a Unix time sent as boot time: refused, and the reason says what it looks like
        core.handle_bearing_payload(1, _bearing(unix + 3.0), 10.0)
        assert "clock" in core.rejections[-1].reason and "Unix" in core.rejections[-1].reason
        with pytest.raises(MessageError, match="clock"):
            Bearing(vehicle=1, time=1.0, azimuth=1.0, frame="world", sigma=0.1, clock="gps")
    finally:
        journal.close()


@contextlib.contextmanager
def _core_on_unix_time(tmp_path, unix: float):
    """A ServiceCore for vehicle 1 that has heard its SYSTEM_TIME (Unix ``unix`` s at boot
    time 2 s): (core, its pymavlink codec, a frame encoder)."""
    from test_policy import Outputs, _mav, _wire

    from robustloc.service.core import ServiceCore

    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    journal = Journal(config.journal)
    try:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
        mav = _mav(1)
        core.handle_mavlink(1, _wire(mav, mav.system_time_encode(int(unix * 1e6), 2000)), 10.0)
        yield core, mav, _wire
    finally:
        journal.close()


@pytest.mark.parametrize("offset", [3600.0, -3600.0], ids=["sensor-clock-1h-ahead", "sensor-clock-1h-behind"])
def test_a_unix_bearing_from_a_clock_an_hour_off_is_refused_naming_the_sensors_clock(tmp_path, offset):
    """A sensor computer whose clock is an hour off the autopilot's GPS time (a time-zone
    slip): its bearing is refused, and the one line says it was a Unix stamp, where that fell
    on the vehicle's boot clock and that the sensor's clock is the suspect, not a late
    bearing "out of order" or a boot time the sensor never sent."""
    unix = 1.8e9
    with _core_on_unix_time(tmp_path, unix) as (core, mav, _wire):
        for ms in (2000, 2100):
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(ms, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
        core.handle_bearing_payload(1, _bearing(unix + 0.05, "unix"), 10.0)   # in sync: accepted
        assert [ev["time"] for kind, _v, ev in core._staged if kind == "bearing"] == [pytest.approx(2.051)]
        staged = list(core._staged)
        core.handle_bearing_payload(1, _bearing(unix + 0.08 + offset, "unix"), 10.0)
        reason = core.rejections[-1].reason
        assert core.counters["rejected.bearing"] == 1 and core._staged == staged
        assert f"Unix time {unix + 0.08 + offset:.3f} s" in reason, reason
        assert "SYSTEM_TIME" in reason and "synchronised with the autopilot's GPS time" in reason, reason
        assert core.vehicles[1].bearing_refusal == reason


def test_a_unix_bearing_that_waited_for_the_first_position_is_refused_in_the_sensors_terms(tmp_path):
    """A Unix-stamped bearing that came before the vehicle's first position waits for it
    (``bearing.before_position``); refused then for its time (the sensor's clock an hour
    behind), its one line names the Unix stamp it was sent with, as one refused at once does,
    not the boot time it was mapped to."""
    unix = 1.8e9
    with _core_on_unix_time(tmp_path, unix) as (core, mav, _wire):
        core.handle_bearing_payload(1, _bearing(unix - 3600.0, "unix"), 10.0)
        assert core.counters["bearing.before_position"] == 1 and core.counters["rejected.bearing"] == 0
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(2000, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
        reason = core.rejections[-1].reason
        assert core.counters["rejected.bearing"] == 1
        assert reason.startswith(f"Unix time {unix - 3600.0:.3f} s predates vehicle 1's first position"), reason
        assert "synchronised with the autopilot's GPS time" in reason, reason
        # or as likely, a sensor's cache of before the service heard the vehicle
        assert "taken before the service heard the vehicle" in reason, reason


def test_a_sensor_started_before_the_service_has_its_older_bearings_refused_counted_over_zenoh(tmp_path):
    """A sensor publishing through the project's bearing publisher, started before the
    service: its cache hands the service (history) a bearing taken 10 s before the service
    heard the vehicle. Nothing places it (no pose of that time): refused, counted once, its
    reason naming that cause as well as the clock; a bearing taken after is accepted."""
    from test_backlog import open_pair

    pair = open_pair()
    link = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
    sensor = declare_bearing_publisher(pair.b, keys.bearing("robustloc", 1))
    unix = time.time()   # at the vehicle's boot time 20 s

    def bearing(t: float, seq: int) -> bytes:
        return Bearing(vehicle=1, time=t, azimuth=1.0, frame="world", sigma=0.1, clock="unix", seq=seq,
                       sensor="example").to_bytes()

    try:
        sensor.put(bearing(unix - 10.0, 0))   # before the service runs
        config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
        with Service(config, session=pair.a) as svc:
            c, vs = svc.core.counters, svc.core.vehicles[1]
            link.send(link.mav.system_time_encode(int(unix * 1e6), 20000))
            link.send(link.mav.attitude_encode(20000, 0, 0, 0.0, 0, 0, 0))
            for ms in (20000, 20250):
                link.send(link.mav.local_position_ned_encode(ms, 0.0, 0.0, 0, 0, 0, 0))
            assert wait_until(lambda: c["rejected.bearing"] == 1, 20), (dict(c), list(svc.core.rejections))
            reason = svc.core.rejections[-1].reason
            assert reason.startswith(f"Unix time {unix - 10.0:.3f} s predates vehicle 1's first position "
                                     "(20.000 s)"), reason
            assert "taken before the service heard the vehicle" in reason, reason
            sensor.put(bearing(unix + 0.2, 1))
            link.send(link.mav.local_position_ned_encode(20500, 0.0, 0.0, 0, 0, 0, 0))
            assert wait_until(lambda: c["bearing.accepted"] == 1, 20), (dict(c), list(svc.core.rejections))
            assert c["rejected.bearing"] == 1 and vs.bearing_refusal == ""
    finally:
        sensor.undeclare()
        link.close()
        pair.b.close()
        pair.a.close()
