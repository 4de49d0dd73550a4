"""The plan after a hand-back starts from where the vehicle is: from the newest of the
telemetry samples that arrived before the operator handed it back, once they are all taken,
not from the newest the worker had taken by then.

Over real Zenoh (a pymavlink autopilot, the service's link thread held by a consumer as in
tests/test_handback_order.py): the rover comes to rest while its samples wait undecoded, and
the resume's wait for them is cut short; the vehicle, already GUIDED and armed (its operator's
"guided"), is ready at once. Before, it was planned there and then from the last sample
decoded, a metre and more short of where it stood.
(docs/reliability.md, "A hand-back is taken in the order things arrived")
"""

from __future__ import annotations

import contextlib
import math
import threading
import time

import pytest
from conftest import query_json, wait_until
from test_handback_order import GUIDED, MANUAL, MISSION, Autopilot, Request, _held
from test_link_backlog import held_link_service

from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing, Plan
from robustloc.service.config import ServiceConfig
from robustloc.service import worker
from robustloc.service.daemon import Service

GRACE = 6.0         # s: backlog_grace, which bounds the first plan's wait after the hand-back
ORDER_WAIT = 0.5    # s: the resume's own wait for the frames before it (min(ORDER_WAIT, backlog_grace))


class Rover(Autopilot):
    """The pymavlink autopilot at ``pos`` (m, LOCAL_NED), which the test moves."""

    def __init__(self, pair) -> None:
        self.pos = (0.0, 0.0)
        super().__init__(pair)

    def ms(self) -> int:
        return 1000 + int(1000 * (time.monotonic() - self.t0))

    def position(self) -> None:
        self.link.send(self.link.mav.local_position_ned_encode(self.ms(), *self.pos, 0, 0, 0, 0))


@contextlib.contextmanager
def _running(tmp_path, monkeypatch, rover_class):
    """A service beside ``rover_class`` (its link thread held later by the test), the mission
    started and a bearing of the rover's own published, so that a plan needs no wait for its
    first look; the resume's wait for the frames before it cut short at ORDER_WAIT s. Yields
    (service, consumer, rover, pair, vehicle state)."""
    monkeypatch.setattr(worker, "ORDER_WAIT", ORDER_WAIT)   # cut short long before the plan's own bound
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0,
                           heartbeat_timeout=3.0, backlog_grace=GRACE)
    with held_link_service(config, rover_class) as (svc, consumer, rover, pair):
        vs = svc.core.vehicles[1]
        assert wait_until(lambda: vs.link == "ready", 20), vs.link
        assert query_json(pair.b, MISSION, {"command": "start"})["ok"]
        pub = pair.b.declare_publisher(keys.bearing("robustloc", 1))
        pub.put(Bearing(vehicle=1, time=rover.ms() / 1000, azimuth=0.3, frame="world", sigma=0.1).to_bytes())
        try:
            yield svc, consumer, rover, pair, vs
        finally:
            pub.undeclare()


def _at_rest_undecoded(svc: Service, rover: Rover, pos: tuple) -> None:
    """The rover (its service's link thread held) at ``pos`` from now, and one of its samples
    there arrived, undecoded: every frame it sends after the move (a heartbeat, then the
    sample) is at ``pos``, and the service's link has those frames decoded or in its inbox."""
    link = svc.links[1]
    with rover.quiet():   # no frame of a round begun before the move
        rover.pos = pos
        sent = rover.link.stats["sent"]
    assert wait_until(lambda: link.stats["received"] + link.backlog["queued"] >= sent + 2, 10), \
        (link.stats, link.backlog, sent)


class FirstPlan:
    """The first plan the service publishes once :meth:`arm` was called, with the telemetry
    sample the worker planned it from (read on the worker, as the plan is published)."""

    def __init__(self, svc: Service) -> None:
        self.svc, self.armed, self.seen = svc, threading.Event(), threading.Event()
        self.plan: Plan | None = None
        self.sample: tuple | None = None
        svc.listeners.append(self._on_output)

    def arm(self) -> None:
        self.armed.set()

    def _on_output(self, topic: str, payload: bytes) -> None:
        if topic != "plan" or not self.armed.is_set() or self.seen.is_set():
            return
        self.plan, self.sample = Plan.from_bytes(payload), self.svc.core.vehicles[1].telemetry[-1]
        self.seen.set()


def test_a_rover_at_rest_behind_an_undecoded_backlog_is_planned_from_where_it_stopped(tmp_path, monkeypatch):
    with _running(tmp_path, monkeypatch, Rover) as (svc, consumer, rover, pair, vs):
        step = svc.core._step()
        assert wait_until(lambda: vs.bearings_used >= 1, 20), vs.bearings_used
        rover.mode = MANUAL   # the operator takes it, drives it 1 m north, and sets GUIDED
        assert wait_until(lambda: vs.control == "paused-by-operator", 10), vs.control
        stale = (1.0, 0.0)
        rover.pos = stale
        rover.mode = GUIDED
        assert wait_until(lambda: vs.mode == GUIDED and vs.telemetry and vs.telemetry[-1][1:] == stale, 10), \
            (vs.mode, list(vs.telemetry)[-2:])
        # the service's link thread held: the rover's samples from here are undecoded
        _held(svc, consumer, rover)
        rest = (1.0, 2.0)
        _at_rest_undecoded(svc, rover, rest)
        first = FirstPlan(svc)
        first.arm()
        resume = Request(pair.b, {"command": "resume", "vehicle": 1})
        assert resume.done.wait(15) and resume.reply["ok"], resume.reply
        assert resume.reply["mission"]["waited"]["complete"] is False, resume.reply   # cut short
        assert vs.control == "service" and vs.link == "ready", (vs.control, vs.link)
        consumer.resume()
        assert first.seen.wait(20), (vs.phase, vs.link, svc.core.counters["vehicle.handback_waited"])
        said = repr((first.plan, first.sample, list(vs.telemetry)[-4:]))
        assert tuple(first.sample[1:]) == rest, said
        assert math.dist(first.plan.target[:2], rest) == pytest.approx(step, abs=1e-6), said
        assert svc.core.counters["vehicle.handback_waited"] >= 1


class DisarmableRover(Rover):
    """:class:`Rover` that its operator disarms (``armed``), armed again by the service's
    MAV_CMD_COMPONENT_ARM_DISARM, and that reports the guided destination it holds, as Rover
    does (POSITION_TARGET_LOCAL_NED); ``targets``: each guided target it took, (x, y, armed then)."""

    def __init__(self, pair) -> None:
        self.armed, self.destination, self.targets = True, None, []
        self.arm_asked = threading.Event()
        super().__init__(pair)
        self.link.add_callback(self._on_command)

    def heartbeat(self) -> None:
        self.link.send(self.link.mav.heartbeat_encode(10, 3, 1 | (128 if self.armed else 0), self.mode, 4))

    def position(self) -> None:
        super().position()
        if self.destination is not None:
            self.link.send(self.link.mav.position_target_local_ned_encode(self.ms(), 1, 3580, *self.destination,
                                                                           0, 0, 0, 0, 0, 0, 0, 0, 0))

    def _on_command(self, msg) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED" and self.mode == GUIDED:
            self.destination = (float(msg.x), float(msg.y))
            self.targets.append((*self.destination, self.armed))
        elif kind == "COMMAND_LONG" and msg.command == 400 and msg.param1 == 1:
            self.armed = True
            self.arm_asked.set()


def test_the_target_where_it_stopped_sent_before_arming_waits_for_the_frames_before_the_hand_back(
        tmp_path, monkeypatch):
    """Its operator disarmed it on its way and it came to rest while its samples waited
    undecoded; the hand-back finds it GUIDED and disarmed. The target where it is, sent before
    the service arms it (so that it does not drive on to the destination it held), is where it
    came to rest, the newest of the samples that arrived before the hand-back, as the first
    plan's start is; not the last decoded one, which armed it would drive back to."""
    with _running(tmp_path, monkeypatch, DisarmableRover) as (svc, consumer, rover, pair, vs):
        # its first move sent, and its destination reported: a disarmed rover holds one
        assert wait_until(lambda: rover.targets and vs.reports.last is not None, 20), (rover.targets, vs.phase)
        rover.armed = False   # its operator disarms it on its way
        assert wait_until(lambda: vs.control == "paused-by-operator", 10), vs.control
        stale = (1.0, 0.0)
        rover.pos = stale
        assert wait_until(lambda: vs.telemetry and vs.telemetry[-1][1:] == stale and not vs.armed, 10), \
            list(vs.telemetry)[-2:]
        _held(svc, consumer, rover)
        rest = (1.0, 2.0)   # where it came to rest, its samples undecoded
        _at_rest_undecoded(svc, rover, rest)
        sent = len(rover.targets)
        resume = Request(pair.b, {"command": "resume", "vehicle": 1})
        assert resume.done.wait(15) and resume.reply["ok"], resume.reply
        assert resume.reply["mission"]["waited"]["complete"] is False, resume.reply   # cut short
        consumer.resume()
        assert rover.arm_asked.wait(20), (vs.link, vs.phase, rover.targets[sent:])
        stays = [t for t in rover.targets[sent:] if not t[2]]   # taken while disarmed: before the arm
        assert stays, rover.targets[sent:]
        assert all(math.dist(t[:2], rest) < 1e-3 for t in stays), (stays, rest)
        assert svc.core.counters["command.stay"] >= 1
