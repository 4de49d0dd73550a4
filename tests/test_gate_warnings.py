"""A sustained stream of outlier bearings makes the estimator's gate refuse most new
bearings again and again, and the estimator restart from its records each time. ``serve``
warns of the first at once and then at most once every GATE_WARNING_INTERVAL s, each line
with how many came since the last, so the log is bounded by time, not by input; the
counter (``estimator.restarts``) counts every restart, and the lines' counts add up to it.
The SITL rover over real Zenoh, its goniometer streaming at 50 Hz with most bearings
uniformly wrong (SIM_BRG_OUTL); the service as ``serve`` runs it."""

from __future__ import annotations

import logging
import math
import re

from conftest import open_zenoh_pair, wait_until
from test_faults_reboot import Rovers

from robustloc.bridges.messages import Bearing

from robustloc.service import estimator_warnings
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

INTERVAL = 2.0   # s: GATE_WARNING_INTERVAL for the SITL test (a minute in the service)
FIRST = re.compile(r"^the gate refused most new bearings: the estimate restarted from its records "
                   r"\(estimator\.restarts (\d+); ")
LATER = re.compile(r"^the gate refused most new bearings: the estimate restarted from its records (\d+) times? "
                   r"since the last such warning (\d+) s ago "
                   r"\((?:(\d+) warnings? held back; )?estimator\.restarts (\d+)\)$")


def _gate_lines(records) -> list[logging.LogRecord]:
    """The gate-restart warnings among ``records``: none may be the estimator's own (one a restart)."""
    gate = [r for r in records if "the gate refused" in r.getMessage()]
    assert not [r for r in gate if getattr(r, "gate_restart", False)], "the estimator warned of each restart itself"
    return gate


def _said(lines: list[str]) -> int:
    """The restarts the lines say, checked line by line: each line's count adds to the
    running total it names, and its held-back warnings are all but one of them."""
    first, later = FIRST.match(lines[0]), [LATER.match(line) for line in lines[1:]]
    assert first is not None and all(later), lines
    total = int(first.group(1))
    for m in later:
        n, held, running = int(m.group(1)), int(m.group(3) or 0), int(m.group(4))
        assert held == n - 1 and running == total + n, lines
        total = running
    return total


def test_an_outlier_stream_is_one_warning_a_minute_with_the_count_and_every_restart_counted(tmp_path, caplog):
    """The service's core on its own clock: converged on 40 steps, then 120 steps whose
    bearing is about 1 rad off (6 s of them): the gate restarts the estimator again and again, one
    line says the first, none the rest until a minute has passed; then one line says how many
    came, and the counter has every one."""
    caplog.set_level(logging.WARNING, logger="robustloc")
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(40):   # the gate is on from the 30th
            rig.step(1)
        est = rig.core.est
        assert est.restarts == 0
        for k in range(120):
            _outlier_step(rig, 1, (1.0 if k % 2 else -1.0) + 0.003 * k)
        restarts = est.restarts
        assert restarts >= 10, restarts
        lines = [r.getMessage() for r in _gate_lines(caplog.records)]
        assert len(lines) == 1 and _said(lines) == 1, lines
        rig.now += estimator_warnings.GATE_WARNING_INTERVAL
        rig.core.tick(rig.now)
        lines = [r.getMessage() for r in _gate_lines(caplog.records)]
        assert len(lines) == 2 and _said(lines) == restarts == rig.core.all_counters()["estimator.restarts"], lines
        assert f"restarted from its records {restarts - 1} times since the last such warning" in lines[1], lines
        rig.core.tick(rig.now + 1.0)
        assert len(_gate_lines(caplog.records)) == 2   # nothing new: nothing said
    finally:
        rig.journal.close()


def _outlier_step(rig: Rovers, v: int, off: float) -> None:
    """As :meth:`Rovers.step` (with the vehicle's heartbeat), a bearing ``off`` rad from the source's."""
    rig.t_ms[v] += 100
    rig.now += 0.05
    rig.heartbeat(v)
    rig.position(v)
    rig.core.tick(rig.now)
    x, y = rig.pos[v]
    rig.core.handle_bearing_payload(v, Bearing(vehicle=v, time=rig.t_ms[v] / 1000, azimuth=math.atan2(1 - y, -x) + off,
                                               frame="world", sigma=0.1).to_bytes(), rig.now)
    rig.core.tick(rig.now)
    targets = [m for vv, m in rig.out.sent if vv == v and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    rig.pos[v] = (float(targets[-1].x), float(targets[-1].y))


def test_a_sustained_outlier_stream_warns_of_the_gates_restarts_by_time_and_counts_each(tmp_path, caplog, monkeypatch):
    """The SITL rover streaming bearings, most of them wrong: the service's lines come at
    least GATE_WARNING_INTERVAL s apart (the last, held back, as it stops), some carry several
    restarts, and together they say every one the counter has."""
    monkeypatch.setattr(estimator_warnings, "GATE_WARNING_INTERVAL", INTERVAL)
    caplog.set_level(logging.WARNING, logger="robustloc")
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=11, lockstep=False,
                                                         params=(("SIM_BRG_OUTL", 0.7), ("SIM_BRG_RATE", 50.0))),
                       session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            est = svc.core.est
            assert wait_until(lambda: est.restarts >= 8, 120), "the gate did not restart the estimator"
        restarts = est.restarts   # the service stopped: what was held back is said
        counted = svc.core.all_counters()["estimator.restarts"]
    finally:
        pair.b.close()
        pair.a.close()
    gate = _gate_lines(caplog.records)
    lines = [r.getMessage() for r in gate]
    assert _said(lines) == restarts == counted, (lines, restarts, counted)
    gaps = [b.created - a.created for a, b in zip(gate, gate[1:-1])]
    assert all(g >= INTERVAL - 0.01 for g in gaps), gaps
    assert len(lines) < restarts, lines   # some were held back and said together
