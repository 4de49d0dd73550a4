"""The shipped example sensor (``examples/bearing_publisher.py``) across a restart of the
service, over the real thing: ``robustloc sim --no-goniometer`` and the example
(``--from-sim-truth``) as processes on ``tcp/127.0.0.1``, the service in process on a SQLite
journal. A bearing the example takes while the service is down (the rover arrives during
the restart) reaches the restarted service from the example's publisher cache and is
judged there: journaled, or refused with its reason. Seen in an operator's session
(2026-12-18): the example put its bearings on a plain publisher, the look of the step the
service was restarted in was gone without a word, and the restarted service waited
``bearing_timeout`` s ("no bearing 5.0 s after arrival: re-planning"). (Judged, it is still
refused when the rover moved in the telemetry the restart missed: its pose is not known.)"""

from __future__ import annotations

import json
import threading

import pytest

from conftest import open_zenoh_pair, wait_until
from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from test_timebase import sim_and_example_sensor


@pytest.mark.slow
def test_a_look_the_example_takes_while_the_service_restarts_reaches_the_restarted_service(tmp_path):
    steps = 6
    pair = open_zenoh_pair()
    # on_complete "none": the service's stop leaves the rover driving its step to the end
    config = ServiceConfig(vehicles=(1,), max_steps=steps, candidates=36, journal=str(tmp_path / "j.db"),
                           on_complete="none")
    seen: list[int] = []          # the example's bearings as a plain subscriber beside the service hears them
    arrivals: list[float] = []    # the simulator's arrivals (its truth)
    lock = threading.Lock()

    def on_bearing(sample) -> None:
        with lock:
            seen.append(Bearing.from_bytes(sample.payload.to_bytes()).seq)

    def on_truth(sample) -> None:
        ev = json.loads(sample.payload.to_bytes())
        if ev.get("event") == "arrival":
            with lock:
                arrivals.append(ev["t"] if "t" in ev else len(arrivals))

    subs = [pair.a.declare_subscriber(keys.bearing("robustloc", 1), on_bearing),
            pair.a.declare_subscriber(keys.sim_truth("robustloc"), on_truth)]
    try:
        with sim_and_example_sensor(pair):
            with Service(config, session=pair.a) as svc:
                vs = svc.core.vehicles[1]
                # stopped while the rover drives a step: its arrival, and the look there, come after
                assert wait_until(lambda: vs.steps >= 2 and vs.phase == "moving", 60, interval=0.001), vs.phase
                with lock:
                    before = (len(arrivals), len(seen))
            # the service is down: the rover arrives and the example looks
            assert wait_until(lambda: len(arrivals) > before[0] and len(seen) > before[1], 30), (arrivals, seen)
            with Journal(config.journal) as j:
                journaled = {e.payload["seq"] for e in j.events(("bearing",))}
            with lock:
                missed = sorted(set(seen) - journaled)
            assert missed, "every look was taken before the service stopped: nothing to recover"
            with Service(config, session=pair.a) as svc:
                assert svc.wait(timeout=90), "mission did not complete"
                refused = [r.reason for r in svc.core.rejections if r.key == "bearing"]
    finally:
        for sub in subs:
            sub.undeclare()
        pair.b.close()
        pair.a.close()
    with Journal(config.journal) as j:
        bearings = [e.payload for e in j.events(("bearing",))]
    assert {b["sensor"] for b in bearings} == {"example"}
    journaled = {b["seq"] for b in bearings}
    for seq in missed:   # each look of the outage: journaled, or refused saying which and why
        assert seq in journaled or any(f"example seq {seq}:" in r for r in refused), (seq, journaled, refused)
