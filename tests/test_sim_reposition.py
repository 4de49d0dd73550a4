"""MAV_CMD_DO_REPOSITION ("fly to here": QGroundControl's go-to, MAVProxy's ``guided``) to the
SITL rover over real UDP, answered as Rover answers it (Rover/GCS_MAVLink_Rover.cpp
handle_command_int_do_reposition; libraries/GCS_MAVLink/GCS_Common.cpp
location_from_command_t, try_command_long_as_command_int)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import wait_until
from robustloc.bridges.geodesy import local_to_geodetic
from robustloc.sim.ardupilot import GUIDED, HOLD
from test_sim_rover import guided_armed, sitl_factory  # noqa: F401  (the fixture)

CHANGE_MODE = M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE


def _reposition(gcs, v, goal, *, speed=-1.0, flags=CHANGE_MODE, frame=M.MAV_FRAME_GLOBAL, alt=None, lat_lon=None):
    """One DO_REPOSITION as a COMMAND_INT to ``goal`` (m, LOCAL_NED), QGroundControl's fields
    by default (param4 NaN, the altitude AMSL); its COMMAND_ACK's result."""
    lat, lon = lat_lon or local_to_geodetic(goal[0], goal[1], v.rover.origin[0], v.rover.origin[1])
    gcs.send("command_int", 1, 1, frame, M.MAV_CMD_DO_REPOSITION, 0, 0, speed, flags, 0.0, math.nan,
             int(round(lat * 1e7)), int(round(lon * 1e7)), v.rover.origin[2] if alt is None else alt)
    ack = gcs.recv("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION, timeout=5, advance=False)
    assert ack is not None, "no COMMAND_ACK"
    return ack.result


def _hold(gcs) -> None:
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


def test_qgcs_go_to_from_hold_enters_guided_and_drives_there(sitl_factory):  # noqa: F811
    v, gcs, *_ = sitl_factory(lockstep=False)
    guided_armed(gcs)
    _hold(gcs)
    assert _reposition(gcs, v, (0.3, -0.2)) == M.MAV_RESULT_ACCEPTED
    assert v.state().mode == GUIDED
    assert wait_until(lambda: math.dist(v.state().believed[:2], (0.3, -0.2)) < 0.012, 10), v.state()


def test_a_reposition_as_a_command_long_is_command_int_only_and_moves_nothing(sitl_factory):  # noqa: F811
    """ArduPilot has no frame for a COMMAND_LONG's location of DO_REPOSITION (only DO_SET_HOME's and
    the ROIs'): it answers COMMAND_INT_ONLY, as MAVLink says for a command it takes only as COMMAND_INT."""
    v, gcs, *_ = sitl_factory(lockstep=False)
    guided_armed(gcs)
    lat, lon = local_to_geodetic(0.3, 0.0, v.rover.origin[0], v.rover.origin[1])
    ack = gcs.command(M.MAV_CMD_DO_REPOSITION, -1, CHANGE_MODE, 0, 0, lat, lon, 0)
    assert ack is not None and ack.result == M.MAV_RESULT_COMMAND_INT_ONLY, ack
    assert v.rover.guided_target is None and not v.state().moving and v.state().mode == GUIDED


def test_a_reposition_that_names_no_location_is_denied_before_any_mode_change(sitl_factory):  # noqa: F811
    """From HOLD with the CHANGE_MODE flag: a NaN altitude (allowed by MAVLink's "NaN: current",
    not by ArduPilot's location check), a local frame, latitude 0 and longitude 0, a latitude past
    90 deg, an altitude beyond 83 km: DENIED, still HOLD, still. Without the flag, outside
    GUIDED: DENIED too."""
    v, gcs, *_ = sitl_factory(lockstep=False)
    guided_armed(gcs)
    _hold(gcs)
    goal = (0.3, 0.1)
    for kind, extra in (("NaN altitude", {"alt": math.nan}), ("local frame", {"frame": M.MAV_FRAME_LOCAL_NED}),
                        ("null island", {"lat_lon": (0.0, 0.0)}), ("latitude 91", {"lat_lon": (91.0, 149.0)}),
                        ("84 km up", {"alt": 84000.0}), ("no CHANGE_MODE", {"flags": 0})):
        assert _reposition(gcs, v, goal, **extra) == M.MAV_RESULT_DENIED, kind
        assert v.state().mode == HOLD and v.rover.guided_target is None and not v.state().moving, kind


def test_a_repositions_speed_is_taken_as_rovers_guided_takes_one(sitl_factory):  # noqa: F811
    """param1 > 0 sets the speed (m/s) for the drive there: taken in GUIDED with a destination;
    from HOLD, Rover's GUIDED is entered stopped, a submode without speed control: FAILED, and
    no destination (ModeGuided::set_desired_speed)."""
    v, gcs, *_ = sitl_factory(lockstep=False)
    guided_armed(gcs)
    assert _reposition(gcs, v, (0.2, 0.0)) == M.MAV_RESULT_ACCEPTED
    assert _reposition(gcs, v, (0.2, 0.3), speed=0.5) == M.MAV_RESULT_ACCEPTED
    assert v.rover.speed_override == 0.5
    _hold(gcs)
    assert _reposition(gcs, v, (0.0, 0.3), speed=0.5) == M.MAV_RESULT_FAILED
    assert v.state().mode == GUIDED and v.rover.guided_target is None
