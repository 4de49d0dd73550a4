"""Clients the service was not written against, over the real thing: a vehicle whose
arming keeps failing while an operator takes it, a second ground station (pymavlink over
UDP) sending the SITL rover somewhere else, and Zenoh gets with odd selectors and requests
(docs/reliability.md#clients-it-has-not-met)."""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time

import zenoh
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, query_json, wait_service_reachable, wait_until, worker_held, zenoh_config
from robustloc.bridges import autopilot, keys
from robustloc.bridges.autopilot import GUIDED, HOLD, GoTo, Mode
from robustloc.bridges.geodesy import local_to_geodetic
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing, Diagnostics
from robustloc.service.config import ServiceConfig
from robustloc.service.core import DIAGNOSTICS_INTERVAL
from robustloc.service.daemon import Service
from robustloc.service.intake import MAX_PAYLOAD
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from test_operator_direct_link import station_beside_the_service

STANDS = 3.0   # s an operator's choice must stand: three of the service's command retries


def registered_vehicle(session, svc: Service) -> MavlinkLink:
    """Vehicle 1 over ``session`` (pymavlink codec): one heartbeat (GUIDED, armed), two
    positions and an attitude, until the service has registered it; its link."""
    link = MavlinkLink(session, 1, side="vehicle", source_system=1, source_component=1)
    link.send(link.mav.heartbeat_encode(10, 3, 1 | 128, 15, 4))
    link.send(link.mav.local_position_ned_encode(1000, 0.0, -0.5, 0, 0, 0, 0))
    link.send(link.mav.local_position_ned_encode(2000, 0.0, -0.5, 0, 0, 0, 0))
    link.send(link.mav.attitude_encode(2000, 0, 0, 0.0, 0, 0, 0))    # its heading: the start pose's
    assert wait_until(lambda: svc.core.vehicles[1].registered, 10)
    return link


class PrearmFailingRover:
    """A vehicle over real Zenoh (pymavlink codec) that boots through INITIALISING to MANUAL,
    obeys DO_SET_MODE once initialised and refuses to arm (an ArduPilot whose pre-arm checks fail), with a
    heartbeat and LOCAL_POSITION_NED at 10 Hz. ``mode`` set from the test is an operator's."""

    def __init__(self, session) -> None:
        self.link = MavlinkLink(session, 1, side="vehicle", source_system=1, source_component=1)
        self.mode, self.armed = int(Mode.INITIALISING), False
        self.allow_arm = False   # set from the test: its pre-arm checks pass
        self.commands: list[tuple[float, int, float]] = []   # (monotonic, command, param2) from the service
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self.link.add_callback(self._on)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def heartbeat(self) -> None:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.link.send(self.link.mav.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      base, self.mode, M.MAV_STATE_ACTIVE))

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set():
            if n == 5:
                self.mode = int(Mode.MANUAL)   # the autopilot's own boot: INITIALISING -> INITIAL_MODE
            self.heartbeat()
            ms = int(1000 * (time.monotonic() - self.t0))
            self.link.send(self.link.mav.local_position_ned_encode(ms, 0.0, 0.0, 0, 0, 0, 0))
            n += 1
            self._stop.wait(0.1)

    def _on(self, msg) -> None:
        if msg.get_type() != "COMMAND_LONG":
            return
        self.commands.append((time.monotonic(), int(msg.command), float(msg.param2)))
        if msg.command == M.MAV_CMD_DO_SET_MODE and self.mode == Mode.INITIALISING:
            result = M.MAV_RESULT_TEMPORARILY_REJECTED
        elif msg.command == M.MAV_CMD_DO_SET_MODE:
            self.mode, result = int(msg.param2), M.MAV_RESULT_ACCEPTED
        elif msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM and self.allow_arm:
            self.armed, result = msg.param1 == 1, M.MAV_RESULT_ACCEPTED
        elif msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = M.MAV_RESULT_FAILED
            self.link.send(self.link.mav.statustext_encode(M.MAV_SEVERITY_CRITICAL, b"PreArm: Throttle below failsafe"))
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        self.link.send(self.link.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))
        self.heartbeat()

    def mode_or_arm_commands(self, since: float) -> list[tuple[float, int, float]]:
        return [c for c in self.commands if c[0] > since and c[1] in (M.MAV_CMD_DO_SET_MODE,
                                                                      M.MAV_CMD_COMPONENT_ARM_DISARM)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.link.close()


def test_an_operator_who_takes_a_vehicle_the_service_cannot_arm_keeps_it(tmp_path):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=10, candidates=36, journal=str(tmp_path / "j.db"))
    try:
        with Service(config, session=pair.a) as svc:
            rover = PrearmFailingRover(pair.b)
            try:
                # leaving INITIALISING is the autopilot's boot, not an operator: the service configures it
                assert wait_until(lambda: rover.mode == GUIDED, 10), rover.commands
                assert wait_until(lambda: svc.core.counters["command.arm"] >= 2, 10), "no arm retried"
                assert svc.core.vehicles[1].control == "service"
                rover.mode = int(HOLD)   # the operator, while the service keeps trying to arm
                rover.heartbeat()
                assert wait_until(lambda: svc.core.vehicles[1].control == "paused-by-operator", 5)
                # counted by the service once it saw the HOLD (a retry it sent just before may
                # still be on the wire): none after it, and the HOLD stands
                c = svc.core.counters
                sent = c["command.arm"], c["command.set_mode"]
                took = time.monotonic()
                while time.monotonic() - took < STANDS:
                    assert rover.mode == HOLD and (c["command.arm"], c["command.set_mode"]) == sent
                    time.sleep(0.05)
                assert rover.mode_or_arm_commands(took + 0.5) == []
                health = query_json(pair.b, keys.service_queryable("robustloc", "health"))
                assert health["vehicles_paused_by_operator"] == [1]
                # the explicit resume hands it back: the service asks for GUIDED again
                back = time.monotonic()
                reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"),
                                   {"command": "resume", "vehicle": 1})
                assert reply["ok"] and reply["mission"]["paused_by_operator"] == {}
                assert wait_until(lambda: rover.mode == GUIDED, 5)
                assert (M.MAV_CMD_DO_SET_MODE, float(GUIDED)) in [(c, p) for _t, c, p in
                                                                   rover.mode_or_arm_commands(back)]
            finally:
                rover.close()
    finally:
        pair.b.close()
        pair.a.close()


def test_a_vehicle_that_keeps_refusing_to_arm_makes_health_degraded_and_says_why(tmp_path):
    """Health is not "ok" while the service commands a vehicle that never becomes ready:
    after NOT_READY_COMMANDS commands it is listed in vehicles_not_ready, and
    service/state shows the autopilot's own reason (its STATUSTEXT); once it arms, ok."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=10, candidates=36, command_retry=0.2,
                           journal=str(tmp_path / "j.db"))
    health_key = keys.service_queryable("robustloc", "health")
    try:
        with Service(config, session=pair.a):
            rover = PrearmFailingRover(pair.b)
            try:
                assert wait_until(lambda: rover.mode == GUIDED, 10), rover.commands
                assert wait_until(lambda: query_json(pair.b, health_key)["vehicles_not_ready"] == [1], 10)
                health = query_json(pair.b, health_key)
                assert health["status"] == "degraded" and health["vehicles_lost"] == []
                # GUIDED commands refused while it boots count toward NOT_READY_COMMANDS too: on a
                # loaded machine it is listed before its first arm refusal (and STATUSTEXT) is back
                state_key = keys.service_queryable("robustloc", "state")
                said = "PreArm: Throttle below failsafe"
                assert wait_until(lambda: query_json(pair.b, state_key)["vehicles"]["1"]["status_text"] == said, 10)
                vehicle = query_json(pair.b, state_key)["vehicles"]["1"]
                assert vehicle["status_text"] == said
                assert vehicle["configure_commands"] >= 5 and vehicle["link"] == "configuring"
                rover.allow_arm = True   # the operator fixed the throttle: the next retry arms it
                assert wait_until(lambda: query_json(pair.b, health_key)["status"] == "ok", 10)
                assert rover.armed and query_json(pair.b, health_key)["vehicles_not_ready"] == []
            finally:
                rover.close()
    finally:
        pair.b.close()
        pair.a.close()


def test_a_second_ground_stations_goto_pauses_the_vehicle_and_stands(tmp_path):
    """A station (system 250) on the rover's own UDP link, which the service does not hear: its
    commands are answered to it alone (Rover's COMMAND_ACK goes on the asking link), its "fly to
    here" (DO_REPOSITION) is seen by the destination the rover then reports."""
    with station_beside_the_service(tmp_path, seed=3, station=250, max_steps=400) as (svc, sitl, gcs, pair):
        c = svc.core.counters
        # another station's refused command is its own business: answered to it, unheard by the service
        refused = c["rejected.mavlink"]
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 0, 9999, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5,
                             condition=f"COMMAND_ACK.command=={M.MAV_CMD_DO_SET_MODE}")
        assert ack is not None and ack.result == M.MAV_RESULT_UNSUPPORTED and ack.target_system == 250
        # the operator sends the rover half a metre north of where it is, in GUIDED (its "fly to
        # here"); one may cross the service's next target on the wire and lose to it before any
        # report shows it (docs: what is not detected): the operator clicks again
        here = sitl.state().believed
        goal = (here[0] + 0.5, here[1])
        lat, lon = local_to_geodetic(goal[0], goal[1], sitl.rover.origin[0], sitl.rover.origin[1])
        deadline = time.monotonic() + 15
        while svc.core.vehicles[1].control != "paused-by-operator" and time.monotonic() < deadline:
            gcs.mav.command_int_send(1, 1, 0, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                     int(round(lat * 1e7)), int(round(lon * 1e7)), 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5,
                                 condition=f"COMMAND_ACK.command=={M.MAV_CMD_DO_REPOSITION} and "
                                           "COMMAND_ACK.target_system==250")
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            wait_until(lambda: svc.core.vehicles[1].control == "paused-by-operator", 1.0)
        assert svc.core.vehicles[1].control == "paused-by-operator", "the operator's fly-to-here was not seen"
        sent = c["command.target"], c["command.target_resent"]
        assert "reports a guided target" in svc.core.vehicles[1].control_reason
        assert c["mavlink.ack_for_other"] == 0 and c["rejected.mavlink"] == refused, dict(c)
        # a target of the service's may have crossed the operator's on the wire: the
        # operator's next one stands
        gcs.mav.command_int_send(1, 1, 0, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                 int(round(lat * 1e7)), int(round(lon * 1e7)), 0)
        # the rover gets where the operator sent it, with nothing from the service meanwhile
        assert wait_until(lambda: abs(sitl.state().believed[0] - goal[0]) < 0.02
                          and abs(sitl.state().believed[1] - goal[1]) < 0.02, 10), sitl.state()
        t0 = time.monotonic()
        while time.monotonic() - t0 < STANDS:   # past the arrival timeout: no re-send, no re-plan
            assert (c["command.target"], c["command.target_resent"]) == sent
            time.sleep(0.05)
        assert sitl.state().mode == GUIDED
        reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"),
                           {"command": "resume", "vehicle": 1})
        assert reply["ok"]
        steps = svc.core.vehicles[1].steps
        assert wait_until(lambda: svc.core.vehicles[1].steps >= steps + 2, 20), "the mission did not go on"


def test_odd_gets_and_misdirected_requests_get_an_error_and_change_nothing(tmp_path):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1, 2), journal=str(tmp_path / "j.db"), autostart=False)
    try:
        with Service(config, session=pair.a) as svc:
            events = svc.core.journal.appended
            plan = keys.plan("robustloc")
            wait_service_reachable(pair.b)   # a get before its session learns of the queryables has no reply
            for selector in (f"{plan}?vehicle=abc", f"{plan}?vehicle=999", f"{plan}?vehicle=-1", f"{plan}?vehicle=",
                             f"{plan}?vehicle=\u00b2", f"{plan}?vehicle=0001", f"{plan}?vehicle={'9' * 5000}"):
                replies = list(pair.b.get(selector, timeout=5.0))
                assert len(replies) == 1 and replies[0].ok is None, selector
                error = json.loads(replies[0].err.payload.to_bytes())
                assert error["ok"] is False and "names no vehicle" in error["error"] and "\n" not in error["error"]
                assert len(error["error"]) < 200, selector   # a long parameter is not echoed whole
            assert wait_until(lambda: svc.core.counters["rejected.get"] == 7, 5)
            # a configured vehicle with no plan yet: no reply, as before the first sample
            assert list(pair.b.get(f"{plan}?vehicle=2", timeout=2.0)) == []
            mission = keys.service_queryable("robustloc", "mission")
            for body in ({"candidates": 90}, {"command": "start", "force": True}, {"comand": "stop"}):
                reply = query_json(pair.b, mission, body)
                assert reply["ok"] is False and "mission request must be" in reply["error"], body
            config_key = keys.service_queryable("robustloc", "config")
            for body in ({"step": 1e-300}, {"max_steps": 10**22}):
                reply = query_json(pair.b, config_key, body)
                assert reply["ok"] is False and "must be" in reply["error"], body
            assert svc.core.mission == "idle" and svc.core.config == config
            assert svc.core.journal.appended == events
            assert svc.core.counters["rejected.mission"] == 3 and svc.core.counters["rejected.config"] == 2
    finally:
        pair.b.close()
        pair.a.close()


def test_an_oversized_request_is_refused_at_the_door_while_the_worker_is_busy(tmp_path):
    """A request larger than MAX_PAYLOAD is refused unread by the queryable's callback (the
    reply the worker would give, counted, nothing done): its payload is neither copied nor held for
    the worker, so it is answered at once even while the worker is busy with a long step,
    and a flood of them holds no memory for it."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    try:
        with Service(config, session=pair.a) as svc:
            wait_service_reachable(pair.b)
            events = svc.core.journal.appended
            with worker_held(svc):   # the worker inside a long update
                for name in ("config", "mission", "health"):
                    key = keys.service_queryable("robustloc", name)
                    t0 = time.monotonic()
                    replies = list(pair.b.get(key, payload=b"{" + b" " * (MAX_PAYLOAD + 1) + b"}", timeout=10.0))
                    assert time.monotonic() - t0 < 1.5, name   # not left to the worker (nor its 5 s expiry)
                    assert len(replies) == 1 and replies[0].ok is not None, (name, replies)   # as the worker's
                    error = json.loads(replies[0].ok.payload.to_bytes())
                    want = "read-only" if name == "health" else f"exceeds {MAX_PAYLOAD}"
                    assert error["ok"] is False and want in error["error"] and "\n" not in error["error"], error
            assert wait_until(lambda: [svc.core.counters[f"rejected.{n}"] for n in ("config", "mission", "health")]
                              == [1, 1, 1], 5), svc.core.counters
            assert svc.core.mission == "idle" and svc.core.config == config and svc.core.journal.appended == events
    finally:
        pair.b.close()
        pair.a.close()


def test_a_write_under_a_wildcard_changes_nothing_and_is_one_counted_refusal(tmp_path):
    """A get with a payload acts only on the queryable whose key it names exactly: under a
    wildcard it pauses no mission and changes no config, gets one error reply and counts
    one refusal, however many queryables the wildcard covers; reads are as before."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=True)
    service_keys = sorted(keys.service_queryable("robustloc", n) for n in keys.SERVICE_QUERYABLES)
    try:
        with Service(config, session=pair.a) as svc:
            # no vehicle is heard: autostart waits, so the mission is started by hand
            assert svc.snapshot()["mission"]["state"] == "idle"
            wait_service_reachable(pair.b)
            assert query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "start"})["ok"]
            events = svc.core.journal.appended
            writes = [("robustloc/service/*", {"command": "pause"}), ("robustloc/**", {"command": "stop"}),
                      ("**", {"candidates": 90}), ("robustloc/*/mission", {"command": "pause"}),
                      ("robustloc/service/mission/**", {"command": "stop"}),
                      ("robustloc/service/con$*", {"criterion": "random"})]
            for n, (selector, body) in enumerate(writes, start=1):
                replies = list(pair.b.get(selector, payload=json.dumps(body).encode(), timeout=5.0))
                assert len(replies) == 1 and replies[0].ok is None, (selector, replies)
                error = json.loads(replies[0].err.payload.to_bytes())
                assert error["ok"] is False and "\n" not in error["error"], selector
                assert "exact key" in error["error"] and repr(selector) in error["error"], error
                assert wait_until(lambda n=n: svc.core.counters["rejected.get"] == n, 5), (selector, svc.core.counters)
            assert svc.core.mission == "running" and svc.core.config == config
            assert svc.core.journal.appended == events
            assert all(svc.core.counters[f"rejected.{k}"] == 0 for k in ("config", "mission", "state", "health"))
            assert [r.key for r in svc.core.rejections] == ["get"] * len(writes)
            assert "exact key" in svc.core.rejections[-1].reason
            # reads under a wildcard answer as before: each queryable once, under its own key
            everything = {str(r.ok.key_expr) for r in pair.b.get("robustloc/**", timeout=5.0) if r.ok}
            assert service_keys == sorted(k for k in everything if "/service/" in k)
            assert len(list(pair.b.get("robustloc/service/*", timeout=5.0))) == len(service_keys)
            # the exact key still writes
            reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "pause"})
            assert reply["ok"] is True and reply["mission"]["state"] == "paused"
            assert svc.core.mission == "paused" and svc.core.counters["rejected.get"] == len(writes)
    finally:
        pair.b.close()
        pair.a.close()


def test_a_burst_of_bearings_does_not_lose_the_vehicles_heartbeat(tmp_path):
    """10 000 bearings as fast as a BLOCK publisher on a peer of its own puts them: the
    vehicle's heartbeats wait behind them in the input queue, but the link's liveness is
    when they arrived."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"),
                           heartbeat_timeout=2.0)
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=3, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 30), "the mission did not start"
            assert query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "pause"})["ok"]
            # a step under way goes on to its end, the rover's bearing on arrival: the burst is stamped
            # after it (older than it by more than reorder_window, the rest would be refused out of order)
            assert wait_until(lambda: svc.core.vehicles[1].phase == "idle", 30), svc.core.vehicles[1].phase
            c = svc.core.counters
            accepted, t = c["bearing.accepted"], svc.core.vehicles[1].telemetry_time
            sensor = zenoh.open(zenoh_config(connect=(pair.endpoint,)))   # a sensor of its own, not the vehicle's link
            assert wait_until(lambda: list(sensor.info.peers_zid()), 10)
            pub = sensor.declare_publisher(keys.bearing("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
            t0 = time.monotonic()
            for i in range(10_000):
                pub.put(Bearing(vehicle=1, time=t, azimuth=1.0 + 1e-4 * i, frame="world", sigma=0.1,
                                sensor="burst", seq=1 + i).to_bytes())
            assert wait_until(lambda: c["bearing.accepted"] - accepted >= 10_000, 60), \
                (c["bearing.accepted"] - accepted, c["rejected.bearing"],
                 [r.reason for r in list(svc.core.rejections)[-2:]])
            drained = time.monotonic() - t0
            assert c["vehicle.heartbeat_lost"] == 0, f"drained in {drained:.1f} s"
            # degraded while it was behind on its input (no command started), ok once caught up
            assert svc.dropped == 0 and wait_until(lambda: svc.health()["status"] == "ok", 10), svc.health()
            pub.undeclare()
            sensor.close()
    finally:
        pair.b.close()
        pair.a.close()


def test_a_flood_of_refused_bearings_is_cheap_counted_exactly_and_each_reason_shown(tmp_path):
    """3 000 bearings the service must refuse (three kinds), as fast as a BLOCK publisher
    on a peer of its own puts them, one good one in the middle: every refusal counted in
    service/state, few diagnostics messages, each kind's reason on one of them, their
    ``suppressed`` counts adding up, and the good bearing used."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1, 2), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0)
    diags: list[Diagnostics] = []
    sub = pair.b.declare_subscriber(keys.diagnostics("robustloc"),
                                    lambda s: diags.append(Diagnostics.from_bytes(s.payload.to_bytes())))
    n = 3000
    try:
        with Service(config, session=pair.a) as svc:
            link = registered_vehicle(pair.b, svc)
            sensor = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
            assert wait_until(lambda: list(sensor.info.peers_zid()), 10)
            pub = sensor.declare_publisher(keys.bearing("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
            bad = [b"{not json", Bearing(vehicle=77, time=1.5, azimuth=0.5, frame="world", sigma=0.1).to_bytes(),
                   Bearing(vehicle=2, time=1.5, azimuth=0.5, frame="world", sigma=0.1).to_bytes()]
            t0 = time.monotonic()
            for i in range(n):
                if i == n // 2:
                    pub.put(Bearing(vehicle=1, time=1.5, azimuth=1.0, frame="world", sigma=0.1).to_bytes())
                pub.put(bad[i % 3])
            state_key = keys.service_queryable("robustloc", "state")
            assert wait_until(lambda: query_json(pair.b, state_key)["counters"].get("rejected.bearing") == n, 60)
            counters = query_json(pair.b, state_key)["counters"]
            assert counters["bearing.accepted"] == 1 and counters["rejected.bearing"] == n
            # the tail of the flood reaches diagnostics within an interval
            assert wait_until(lambda: diags and diags[-1].counters.get("rejected.bearing") == n, 10)
            elapsed = time.monotonic() - t0
            assert len(diags) <= 3 + elapsed / DIAGNOSTICS_INTERVAL, (len(diags), elapsed)
            assert diags[0].counters["rejected.bearing"] == 1 and diags[0].suppressed == {}   # the first at once
            reasons = {r.reason for d in diags for r in d.last_rejections}
            for shown in ("undecodable", "vehicle 77 published on vehicle 1's key", "vehicle 2 published on vehicle 1's key"):
                assert any(r.startswith(shown) for r in reasons), (shown, reasons)
            suppressed = sum(d.suppressed.get("bearing", 0) for d in diags)
            assert n - len(diags) <= suppressed <= n - 1
            assert svc.dropped == 0
            pub.undeclare()
            sensor.close()
            link.close()
    finally:
        sub.undeclare()
        pair.b.close()
        pair.a.close()


def test_only_the_canonical_bearing_key_is_a_vehicles_key(tmp_path):
    """Vehicle 1's bearing on ``robustloc/01/bearing``, ``+1``, `` 1``, ``1.0`` (keys an ACL
    on ``robustloc/1/bearing`` does not match) is refused with one counted reason naming the
    key, never journaled as vehicle 1's; vehicle 2's on vehicle 1's key says they disagree
    (not ``unknown vehicle 2``); the same bearing on the canonical key is used."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0)
    try:
        with Service(config, session=pair.a) as svc:
            link = registered_vehicle(pair.b, svc)
            # the last: more digits than int() converts (it raised in the pump, which then delivered nothing more)
            odd = ["robustloc/01/bearing", "robustloc/+1/bearing", "robustloc/ 1/bearing", "robustloc/1.0/bearing",
                   "robustloc/" + "1" * 5000 + "/bearing"]
            for i, key in enumerate(odd):
                pair.b.put(key, Bearing(vehicle=1, time=1.5, azimuth=0.5, frame="world", sigma=0.1,
                                        seq=i).to_bytes())
            pair.b.put(keys.bearing("robustloc", 1), Bearing(vehicle=2, time=1.5, azimuth=0.5, frame="world",
                                                             sigma=0.1, seq=9).to_bytes())
            pair.b.put(keys.bearing("robustloc", 1), Bearing(vehicle=1, time=1.5, azimuth=0.5, frame="world",
                                                             sigma=0.1, seq=10).to_bytes())
            state_key = keys.service_queryable("robustloc", "state")
            assert wait_until(lambda: query_json(pair.b, state_key)["counters"].get("rejected.bearing") == 6 and
                              query_json(pair.b, state_key)["counters"].get("bearing.accepted") == 1, 20)
            reasons = [r.reason for r in list(svc.core.rejections)]
            for key in odd:
                assert any(r.startswith(f"bearing on {key[:80]!r}: not a vehicle's bearing key") for r in reasons), key
            assert all(p.is_alive() for p in svc.bearing_pump._pumps)
            assert "vehicle 2 published on vehicle 1's key" in reasons
            assert not any("unknown vehicle" in r for r in reasons)
            assert [e.payload["seq"] for e in svc.journal.events(("bearing",))] == [10]
            link.close()
    finally:
        pair.b.close()
        pair.a.close()


def test_a_vehicle_with_another_system_id_on_the_key_is_named_while_the_service_waits(tmp_path):
    """ArduPilot with SYSID_THISMAV 2 behind a bridge started for vehicle 1: its frames come on
    vehicle 1's key. They are never taken for vehicle 1's, and the waiting line says whose they are."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"))
    try:
        with Service(config, session=pair.a) as svc, \
                MavlinkLink(pair.b, 1, side="vehicle", source_system=2, source_component=1) as wrong:
            def beat():
                wrong.send(wrong.mav.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, M.MAV_STATE_ACTIVE))
                return "frames of system 2 come on vehicle 1's key" in (svc.waiting_report() or "")
            assert wait_until(beat, 10, interval=0.2), svc.waiting_report()
            assert svc.core.vehicles[1].link == "waiting" and svc.core.counters["mavlink.wrong_system"] >= 1
            assert "robustloc/1/mavlink/out" in svc.waiting_report()
    finally:
        pair.b.close()
        pair.a.close()


def test_a_second_ground_station_on_the_zenoh_link_driving_the_rover_pauses_it(tmp_path):
    """A station of its own (system 250) on the rover's ``mavlink/in`` key sends it a position
    target in GUIDED (no COMMAND_ACK comes for that): the service stops sending its own."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"),
                           arrival_timeout=1.0)
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=4, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl, \
                MavlinkLink(pair.b, 1, side="gcs", source_system=250, source_component=190) as station:
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 3, 30), "the mission did not start"
            c = svc.core.counters
            station.send(station.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            station.send(station.mav.param_request_list_encode(1, 1))   # looking is not driving
            here = sitl.state().believed
            goal = (here[0] - 0.3, here[1] + 0.2)
            station.send(autopilot.encode(station.mav, 1, GoTo(goal[0], goal[1])))
            assert wait_until(lambda: svc.core.vehicles[1].control == "paused-by-operator", 5)
            assert c["mavlink.other_station_command"] == 1
            assert "system 250 sent it SET_POSITION_TARGET_LOCAL_NED" in svc.core.vehicles[1].control_reason
            sent = c["command.target"], c["command.target_resent"]
            # a target of the service's may have crossed the operator's on the wire: the
            # operator's next one stands
            station.send(autopilot.encode(station.mav, 1, GoTo(goal[0], goal[1])))
            assert wait_until(lambda: math.dist(sitl.state().believed[:2], goal) < 0.02, 10), sitl.state()
            t0 = time.monotonic()
            while time.monotonic() - t0 < STANDS:   # past the arrival timeout: nothing from the service
                assert (c["command.target"], c["command.target_resent"]) == sent
                time.sleep(0.05)
            assert math.dist(sitl.state().believed[:2], goal) < 0.02
    finally:
        pair.b.close()
        pair.a.close()


def test_the_services_own_end_of_mission_hold_is_not_an_operator_when_the_mission_restarts(tmp_path):
    """stop sends the on_complete HOLD; the vehicle reports it; a new start configures the
    vehicle again (GUIDED) instead of taking that HOLD for an operator's."""
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        core, vs = rig.core, rig.core.vehicles[1]
        for _ in range(3):
            rig.step(1)
        core.mission_command("stop")
        rig.now += 1.0
        rig.heartbeat(1, mode=int(HOLD), armed=True)   # the service's own on_complete action
        sent = len(rig.out.sent)
        core.mission_command("start")
        rig.now += 1.0
        rig.heartbeat(1, mode=int(HOLD), armed=True)
        core.tick(rig.now)
        assert vs.control == "service" and core.counters["vehicle.paused_by_operator"] == 0
        modes = [m for _v, m in rig.out.sent[sent:] if m.get_type() == "COMMAND_LONG"
                 and m.command == M.MAV_CMD_DO_SET_MODE and m.param2 == GUIDED]
        assert modes, "the restarted mission did not ask for GUIDED again"
    finally:
        rig.journal.close()


def test_a_reboot_while_the_service_configures_a_vehicle_is_not_an_operator(tmp_path):
    """Entering INITIALISING (a power cycle to clear a failing pre-arm check) is the
    autopilot's own boot, not a ground station taking the vehicle."""
    from test_faults_reboot import Rovers

    class Disarmed(Rovers):   # its first heartbeat already GUIDED but disarmed: it never arms
        def heartbeat(self, v, mode=GUIDED, armed=False):
            super().heartbeat(v, mode, armed)

    rig = Disarmed(tmp_path, vehicles=(1,))
    try:
        core, vs = rig.core, rig.core.vehicles[1]
        rig.position(1)
        for _ in range(3):   # GUIDED but disarmed: the service keeps asking to arm
            rig.now += 1.5
            rig.heartbeat(1, mode=GUIDED, armed=False)
            rig.position(1)
            core.tick(rig.now)
        assert vs.link == "configuring" and core.counters["command.arm"] >= 2
        rig.now += 1.0
        rig.heartbeat(1, mode=int(Mode.INITIALISING), armed=False)
        rig.now += 0.5
        rig.heartbeat(1, mode=int(Mode.MANUAL), armed=False)
        assert vs.control == "service" and core.counters["vehicle.paused_by_operator"] == 0
    finally:
        rig.journal.close()


def test_stick_and_rc_release_traffic_is_not_a_takeover_but_an_rc_override_is():
    """A ground station with a joystick streams MANUAL_CONTROL; RC_CHANNELS_OVERRIDE with
    every channel 0 (release) or UINT16_MAX (ignore) drives nothing."""
    mav = M.MAVLink(None, 250, 190)
    assert autopilot.takeover_by(mav.manual_control_encode(1, 0, 0, 500, 0, 0), 1) is None
    assert autopilot.takeover_by(mav.rc_channels_override_encode(1, 1, *([0] * 8)), 1) is None
    assert autopilot.takeover_by(mav.rc_channels_override_encode(1, 1, *([65535] * 8)), 1) is None
    assert autopilot.takeover_by(mav.rc_channels_override_encode(1, 1, *([65535] * 8), *([65534] * 10)), 1) is None
    drive = mav.rc_channels_override_encode(1, 1, 1500, *([65535] * 7))
    assert autopilot.takeover_by(drive, 1) == "RC_CHANNELS_OVERRIDE"
    assert autopilot.takeover_by(drive, 2) is None   # addressed to another vehicle


def test_a_bearing_with_a_field_of_the_wrong_type_is_refused_naming_it_as_the_loaders_do(tmp_path):
    """A foreign sensor's bearing over real Zenoh with ``"time": "1.5"`` (a string): refused,
    counted under rejected.bearing, its reason naming the field and the value in JSON's words
    (robustloc.errors.kind_text), nothing journaled; the same bearing with a number is used."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0)
    try:
        with Service(config, session=pair.a) as svc:
            link = registered_vehicle(pair.b, svc)
            good = json.loads(Bearing(vehicle=1, time=1.5, azimuth=0.5, frame="world", sigma=0.1, seq=1).to_bytes())
            pair.b.put(keys.bearing("robustloc", 1), json.dumps(good | {"time": "1.5", "seq": 0}).encode())
            pair.b.put(keys.bearing("robustloc", 1), json.dumps(good).encode())
            state_key = keys.service_queryable("robustloc", "state")
            assert wait_until(lambda: query_json(pair.b, state_key)["counters"].get("rejected.bearing") == 1 and
                              query_json(pair.b, state_key)["counters"].get("bearing.accepted") == 1, 20)
            reasons = [r.reason for r in list(svc.core.rejections)]
            assert "undecodable: bearing: field 'time' must be a number, got the string '1.5'" in reasons, reasons
            assert [e.payload["seq"] for e in svc.journal.events(("bearing",))] == [1]
            link.close()
    finally:
        pair.b.close()
        pair.a.close()


def test_hostile_json_bearings_are_refused_each_with_its_reason_and_never_journaled(tmp_path):
    """A client bug's bearings over real Zenoh, each otherwise valid: a name given twice
    (``"azimuth"``, each value valid: which is meant?), a BOM, invalid UTF-8 in a string,
    NaN, 1e400 (and a sigma or azimuth of 400 digits: an int no float holds), a 2**70 vehicle, ``-0`` as the vehicle, 10 000 levels of nesting in an unknown
    field, an empty payload, an optional field given as null. Each is refused, counted once
    under rejected.bearing, its reason one line on diagnostics naming what is wrong, and
    nothing of it is journaled; the valid bearing sent after them is used."""
    good = json.loads(Bearing(vehicle=1, time=1.5, azimuth=0.5, frame="world", sigma=0.1, seq=1).to_bytes())
    text = json.dumps(good)
    hostile = {
        text[:-1] + ', "azimuth": 2.0}': "undecodable: bearing: payload key 'azimuth' appears more than once",
        text[:-1] + ', "vehicle": 1}': "undecodable: bearing: payload key 'vehicle' appears more than once",
        "\ufeff" + text: "undecodable: bearing: payload is not JSON",
        text.replace('"world"', '"wor\udcffld"'): "undecodable: bearing: payload is not UTF-8",
        text.replace('"azimuth": 0.5', '"azimuth": NaN'): "non-finite number NaN",
        text.replace('"sigma": 0.1', '"sigma": 1e400'): "undecodable: bearing: field 'sigma'",
        text.replace('"sigma": 0.1', '"sigma": 1' + "0" * 400): "undecodable: bearing: field 'sigma' is beyond",
        text.replace('"azimuth": 0.5', '"azimuth": -' + "9" * 400): "undecodable: bearing: field 'azimuth' is beyond",
        text.replace('"vehicle": 1', f'"vehicle": {2**70}'): "undecodable: bearing: field 'vehicle'",
        text.replace('"vehicle": 1', '"vehicle": -0'): "vehicle 0 published on vehicle 1's key",
        text[:-1] + ', "x": ' + "[" * 10_000 + "]" * 10_000 + "}": "undecodable: bearing: payload is nested too deeply",
        "": "undecodable: bearing: payload is not JSON",
        text.replace('"clock": "boot"', '"clock": null'): "field 'clock' must be one of ('boot', 'unix'), got null",
    }
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0)
    diagnostics: list[dict] = []
    sub = pair.b.declare_subscriber(keys.diagnostics("robustloc"),
                                    lambda s: diagnostics.append(json.loads(s.payload.to_bytes())))
    try:
        with Service(config, session=pair.a) as svc:
            link = registered_vehicle(pair.b, svc)
            for payload in hostile:
                pair.b.put(keys.bearing("robustloc", 1), payload.encode("utf-8", "surrogateescape"))
            pair.b.put(keys.bearing("robustloc", 1), text.encode())
            state_key = keys.service_queryable("robustloc", "state")
            assert wait_until(lambda: query_json(pair.b, state_key)["counters"].get("bearing.accepted") == 1, 20)
            assert query_json(pair.b, state_key)["counters"].get("rejected.bearing") == len(hostile)
            assert [(e.payload["seq"], e.payload["azimuth"]) for e in svc.journal.events(("bearing",))] == [(1, 0.5)]
            # diagnostics carries each reason, one line each (a burst is coalesced: the newest 50)
            assert wait_until(lambda: diagnostics and diagnostics[-1]["counters"].get("rejected.bearing") == len(hostile),
                              10)
            reasons = [r["reason"] for r in diagnostics[-1]["last_rejections"] if r["key"] == "bearing"]
            assert len(reasons) == len(hostile), reasons
            for reason, expected in zip(reasons, hostile.values()):
                assert expected in reason and "\n" not in reason, (expected, reason)
            link.close()
    finally:
        sub.undeclare()
        pair.b.close()
        pair.a.close()


def test_a_sensor_with_a_long_name_is_refused_with_the_reason_whole(tmp_path):
    """A client bug names its sensor with 2 000 characters (its config dumped into the
    field) and re-uses a bearing's (sensor, seq, time) with another azimuth, then sends a
    bearing still ahead of the telemetry after its wait: each refusal, on diagnostics and in
    health's bearings_refused, names the sensor short and keeps what is wrong ("conflict",
    "ahead of its telemetry") within the reason's length, instead of 400 characters of name."""
    name = "cfg{" + "x" * 2000 + "}"
    first = Bearing(vehicle=1, time=1.5, azimuth=0.5, frame="world", sigma=0.1, sensor=name, seq=1)
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0)
    try:
        with Service(config, session=pair.a) as svc:
            link = registered_vehicle(pair.b, svc)
            key, health_key = keys.bearing("robustloc", 1), keys.service_queryable("robustloc", "health")
            pair.b.put(key, first.to_bytes())
            pair.b.put(key, dataclasses.replace(first, azimuth=0.7).to_bytes())   # its key, another value
            assert wait_until(lambda: svc.core.counters["bearing.conflict"] == 1, 20)
            pair.b.put(key, dataclasses.replace(first, time=4.0, seq=2).to_bytes())   # 2 s ahead, after its wait too
            assert wait_until(lambda: svc.core.counters["bearing.ahead_of_telemetry"] == 1, 20)
            reasons = [r.reason for r in list(svc.core.rejections) if r.key == "bearing"]
            assert len(reasons) == 2, reasons
            assert "conflict, refused" in reasons[0] and "ahead of its telemetry" in reasons[1], reasons
            for reason in reasons:
                assert reason.startswith("vehicle 1 'cfg{xxx") and "(2007 characters)" in reason, reason
                assert len(reason) < 300 and "... (" not in reason.partition("(2007 characters)")[2], reason
            refused = query_json(pair.b, health_key)["bearings_refused"]["1"]
            assert refused["since_accepted"] == 2 and refused["last"] == reasons[1], refused
            assert [e.payload["azimuth"] for e in svc.journal.events(("bearing",))] == [0.5]
            link.close()
    finally:
        pair.b.close()
        pair.a.close()
