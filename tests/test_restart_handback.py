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
