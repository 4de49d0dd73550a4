"""A GUIDED destination across a disarm, as ArduPilot Rover keeps it (docs/ardupilot.md, section
5): disarmed short of it, the rover stops and keeps reporting it; armed again (still GUIDED),
it drives on to it. The service, handed back a rover its operator disarmed on its way, gives
it a target where it is before arming it, so that it does not drive on to the move given up
at the hand-back before the next plan comes, and plans that move from where the rover stopped.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from conftest import query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED
from robustloc.bridges.messages import Plan
from robustloc.service.daemon import Service
from robustloc.sim.protocol import Rover
from robustloc.sim.scenarios import PRESETS
from test_operator import MAVPROXY, _beside_mavproxy, _close, _say
from test_sim_rover import Recorder, _gcs_msg

PAPER = PRESETS["paper-2016"]


def _guided_to(rover: Rover, x: float, y: float) -> None:
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, 1, 3580, x, y, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)


def test_disarmed_short_of_its_guided_destination_the_rover_keeps_it_and_drives_on_once_armed():
    rover = Rover(PAPER, seed=5)
    rover.transports.append(Recorder())
    rover.set_mode(GUIDED)
    rover.arm(True)
    _guided_to(rover, 0.1, 0.0)
    rover.advance(300_000, 0.0)   # 0.3 s of a 1 s leg
    rover.arm(False)
    mid = rover.belief.copy()
    assert 0.0 < mid[0] < 0.1 and not rover.busy
    rover.advance(1_000_000, 0.0)   # disarmed: it stays, and reports the destination it holds
    assert np.array_equal(rover.belief, mid) and rover.legs_completed == 0
    assert rover.destination() == pytest.approx([0.1, 0.0])
    rover.arm(True)                 # armed again in GUIDED: on to it, from where it stopped
    assert rover.busy
    while rover.busy:
        rover.advance(20_000, 0.0)
    assert rover.belief == pytest.approx([0.1, 0.0], abs=1e-6) and rover.legs_completed == 1   # (float32 on the wire)
    # at its destination, a disarm and an arm drive nothing (no leg, no arrival)
    rover.arm(False)
    rover.arm(True)
    assert not rover.busy and rover.legs_completed == 1
    # a mode change drops it (Rover enters GUIDED stopped, with none): disarmed short of a new
    # one, then HOLD and GUIDED again, arming drives nowhere
    _guided_to(rover, 0.2, 0.0)
    rover.advance(300_000, 0.0)
    rover.arm(False)
    rover.set_mode(4)
    rover.set_mode(GUIDED)
    rover.arm(True)
    assert not rover.busy and rover.destination() is None


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_a_rover_its_operator_disarmed_on_its_way_is_held_where_it_stopped_when_armed_after_the_hand_back(tmp_path):
    """MAVProxy's ``disarm`` while the rover drives to the service's target (GUIDED): the rover
    stops and is its operator's. The resume hands it back: the service sends it a target
    where it stopped, then arms it; the rover starts no leg toward the target it held (the
    move given up), and the first plan after the hand-back is a step from where it stopped."""
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=8, scenario="field-100m",
                                                     params=(("WP_SPEED", 1.0),))   # 2 s a step
    legs: list = []   # the legs the rover starts: (believed start, believed end)
    started, seen = threading.Event(), []
    start_leg = sitl.rover.start_leg

    def spy(target, *args, **kwargs):
        if started.is_set():
            legs.append((tuple(sitl.rover.belief), (float(target[0]), float(target[1]))))
        return start_leg(target, *args, **kwargs)

    sitl.rover.start_leg = spy
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]

            def first_plan(topic: str, payload: bytes) -> None:
                if topic == "plan" and started.is_set() and not seen:
                    seen.append((Plan.from_bytes(payload), vs.telemetry[-1]))

            svc.listeners.append(first_plan)
            assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
            assert wait_until(lambda: vs.steps >= 2 and vs.phase == "moving" and sitl.state().moving, 120), \
                (vs.steps, vs.phase, sitl.state())
            _say(proc, "disarm")
            assert wait_until(lambda: vs.control == "paused-by-operator" and not vs.armed, 10), \
                "\n".join(out.lines[-20:])
            assert wait_until(lambda: not sitl.state().moving, 10), sitl.state()
            old = vs.target
            held = tuple(sitl.rover.destination())
            assert math.dist(held, old) < 1e-3, (held, old)   # the service's target, kept across the disarm
            where = tuple(sitl.state().believed[:2])
            assert math.dist(where, old) > 0.5, (where, old)  # stopped short of it
            stays = svc.core.counters["command.stay"]
            started.set()
            reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"),
                               {"command": "resume", "vehicle": 1})
            assert reply["ok"], reply
            assert wait_until(lambda: seen and sitl.state().armed, 30), (vs.link, vs.phase, sitl.state())
            plan, sample = seen[0]
            said = repr((plan, sample, where, old, legs))
            assert math.dist(sample[1:], where) < 1e-3, said
            assert math.dist(plan.target[:2], where) == pytest.approx(PRESETS["field-100m"].step, abs=1e-3), said
            assert wait_until(lambda: legs, 10), said
            # no leg toward the old target: the first is the plan's, from where it stopped
            assert all(math.dist(end, old) > 1e-3 for _start, end in legs), said
            assert math.dist(legs[0][1], plan.target[:2]) < 1e-3 and math.dist(legs[0][0], where) < 1e-3, said
            assert svc.core.counters["command.stay"] > stays
    finally:
        _close(proc, pair)
