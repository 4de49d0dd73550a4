"""A hand-back read back from the journal forgets the targets sent before the takeover, as the
live hand-back does: the destination the vehicle reports until the service's next target is
its operator's, handed back with it, and no takeover. In process, over a real SQLite journal
(tests/test_restart_operator.py's rig); over ``robustloc serve`` restarts, the SITL rover on
Zenoh and a ground station on its own UDP link: tests/test_restart_handback_sitl.py."""

from __future__ import annotations

import pytest

from robustloc.bridges.autopilot import GUIDED
from test_restart_operator import _driven, _heard, _lose_link, _report, _restart, _targets

#: the operator's "fly to here" (m, LOCAL_NED), over the station's own link
THERE = (40.0, -60.0)


@pytest.mark.parametrize("restarted", [False, True])
def test_a_vehicle_handed_back_in_guided_with_its_operators_destination_is_driven_on_also_after_a_restart(
        tmp_path, restarted):
    """Its operator's "fly to here" (seen in the destination it reports: a takeover), then a
    hand-back while its link is lost, so that no target of the service follows it. When the
    link comes back, still GUIDED and armed, it reports the operator's destination: live, the
    service drives it on from there; restarted on the journal, the same (before, the restored
    service judged that report against the targets planned before the takeover and took it
    for a new takeover: the vehicle was paused again and never driven)."""
    rig = _driven(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        rig.report(1)   # its destination the service's own, then another's
        rig.t_ms[1] += 100
        _report(rig, 1, *THERE)
        assert vs.control == "paused-by-operator" and "the service did not send" in vs.control_reason
        rig.pos[1] = THERE   # it drove there
        _heard(rig, 1, GUIDED, True, seconds=1.0)
        _lose_link(rig)
        assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        assert (vs.control, vs.link, vs.phase, vs.target) == ("service", "lost", "idle", None)
        assert list(vs.reports.own) == []
        if restarted:
            rig = _restart(rig, tmp_path)
            vs = rig.core.vehicles[1]
            assert (vs.control, vs.phase, vs.target) == ("service", "idle", None)
            assert list(vs.reports.own) == [], vs.reports.own   # as live: none of the service's targets stands
        sent = _targets(rig)
        rig.heartbeat(1)          # back, still GUIDED and armed
        _report(rig, 1, *THERE)   # its destination: the operator's, handed back
        _heard(rig, 1, GUIDED, True, seconds=2.0)
        assert vs.control == "service", vs.control_reason
        assert rig.core.counters["vehicle.paused_by_operator"] == (0 if restarted else 1)
        assert vs.link == "ready" and vs.phase == "moving" and _targets(rig) == sent + 1
        step = rig.core.mission_model.step
        assert abs(((vs.target[0] - THERE[0]) ** 2 + (vs.target[1] - THERE[1]) ** 2) ** 0.5 - step) < 1e-4
    finally:
        rig.journal.close()


@pytest.mark.parametrize("reported", ["its own", "an operator's"])
def test_a_restart_after_the_target_where_it_is_judges_the_reported_destination_against_it(tmp_path, reported):
    """Its operator disarms it, the resume hands it back, and the service gives it a target
    where it is (journaled: a ``target`` event) before arming it; the service is restarted
    before its next plan, the vehicle then GUIDED and armed. Restored, that target is the
    service's own: reported, the vehicle is driven on at once; an operator's destination
    reported instead (a "fly to here" made while the service was down) is a takeover, and no
    target goes over it. Before, the restored service knew no target of its own: it judged no
    report and its next plan replaced the operator's destination."""
    rig = _driven(tmp_path)
    try:
        rig.report(1)
        _heard(rig, 1, GUIDED, False, seconds=1.0)   # the operator's disarm
        assert rig.core.vehicles[1].control == "paused-by-operator"
        assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        _heard(rig, 1, GUIDED, False, seconds=1.5)   # the stay, then the arm (not taken yet)
        stay = [m for v, m in rig.out.sent if v == 1 and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][-1]
        here = (float(stay.x), float(stay.y))
        assert [tuple(e.payload["target"]) for e in rig.journal.events(("target",))][-1] == here
        rig = _restart(rig, tmp_path)
        vs = rig.core.vehicles[1]
        assert list(vs.reports.own) == [here]
        rig.heartbeat(1)   # GUIDED and armed now
        assert vs.reports.gate is not None and _targets(rig) == 0   # its destination first
        _report(rig, 1, *(here if reported == "its own" else THERE))
        _heard(rig, 1, GUIDED, True, seconds=1.0)
        if reported == "its own":
            assert vs.control == "service" and vs.link == "ready" and _targets(rig) == 1, vs.control_reason
            assert rig.core.counters["vehicle.no_target_report"] == 0   # on at once, not at the wait's end
        else:
            assert vs.control == "paused-by-operator" and "the service did not send" in vs.control_reason
            _heard(rig, 1, GUIDED, True, seconds=5.0)
            assert _targets(rig) == 0
    finally:
        rig.journal.close()
