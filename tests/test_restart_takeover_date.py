"""A takeover made while the service was down is dated at the newest sample the journal holds
of the vehicle, not at the newest live sample the restarted service took before the heartbeat
that shows it: a bearing taken after that date is its operator's. In process, over a real
SQLite journal (tests/test_restart_operator.py's rig)."""

from __future__ import annotations

from robustloc.bridges.autopilot import MANUAL
from test_restart_operator import _driven, _restart


def test_a_takeover_made_while_the_service_was_down_is_dated_at_the_journals_newest_sample(tmp_path):
    rig = _driven(tmp_path)
    rig = _restart(rig, tmp_path)   # the vehicles' clocks went on 30 s meanwhile
    try:
        vs = rig.core.vehicles[1]
        journaled = max([a[0] for a in vs.anchors] + [float(vs.pose_times[-1])])
        for _ in range(3):   # live telemetry comes first (10 Hz against a 1 Hz heartbeat)
            rig.t_ms[1] += 100
            rig.position(1)
        live = vs.telemetry_time
        assert live > journaled + 29.0
        rig.heartbeat(1, MANUAL, True)   # the operator's MANUAL, made while the service was down
        assert vs.control == "paused-by-operator" and "while the service was down" in vs.control_reason, \
            vs.control_reason
        assert vs.operator_since == journaled, (vs.operator_since, journaled, live)
        taken = [e.payload for e in rig.journal.events(("control",))
                 if e.payload.get("control") == "paused-by-operator"]
        assert taken[-1]["since"] == journaled, taken[-1]
        assert not vs.completes_step(live)
    finally:
        rig.journal.close()
