"""`robustloc sim`'s start line (the seed of a run, so that `--seed` reruns it) and a fleet scenario's starts."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port

from robustloc.cli import main
from robustloc.sim.rover import RoverMotion
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sensors import noise_streams


def start_line(capsys, *args: str) -> str:
    udp = f"udpout:127.0.0.1:{free_port('udp')}"
    assert main(["sim", "--no-zenoh", "--udp", udp, "--duration", "0.2", *args]) == 0
    return capsys.readouterr().out.splitlines()[0]


def test_the_start_line_names_the_seed_and_that_seed_reruns_it(capsys):
    line = start_line(capsys)
    m = re.search(r"running, seed (\d+) \(--seed reruns it\)", line)
    assert m, line
    seed = int(m.group(1))
    assert f"seed {seed} " in start_line(capsys, "--seed", str(seed))
    # a random run's noise streams are those of --seed with the value it printed
    rover = RoverMotion(PRESETS["paper-2016"])
    again = RoverMotion(PRESETS["paper-2016"], seed=rover.seed_sequence.entropy)
    for a, b in zip(noise_streams(rover.seed_sequence), noise_streams(again.seed_sequence)):
        assert (a.random(8) == b.random(8)).all()


FLEET = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "fleet-3.toml"


def test_vehicle_2_of_a_fleet_scenario_starts_at_its_second_start():
    """`robustloc sim --vehicle 2` on a fleet's scenario (a real process, stopped by SIGTERM):
    its telemetry (pymavlink over a real UDP socket) comes from system id 2 at the scenario's
    second start."""
    from pymavlink import mavutil

    from robustloc.sim.scenarios import load_scenario

    port = free_port("udp")
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    proc = subprocess.Popen([sys.executable, "-m", "robustloc", "sim", "--no-zenoh", "--udp",
                             f"udpout:127.0.0.1:{port}", "--duration", "120", "--vehicle", "2",
                             "--scenario", str(FLEET), "--seed", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        msg = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=60)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        gcs.close()
    assert proc.returncode == 0, err
    assert msg is not None and msg.get_srcSystem() == 2
    second = load_scenario(FLEET).vehicles[0].start
    assert (msg.x, msg.y) == pytest.approx(second, abs=1e-6)
    assert "vehicle 2 (fleet-3, start 0.866025, 1.5) running" in out, out


def test_a_vehicle_beyond_the_fleet_is_refused_in_one_line(capsys):
    assert main(["sim", "--no-zenoh", "--udp", f"udpout:127.0.0.1:{free_port('udp')}", "--duration", "0.2",
                 "--vehicle", "4", "--scenario", str(FLEET)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has 3 vehicle(s): no vehicle 4" in err, err


def test_a_fleets_rovers_draw_independent_noise_and_meet_the_comparisons():
    """With one ``--seed`` for every rover of a fleet scenario, vehicle 1 draws the one-robot
    rover's noise and vehicle N > 1 its own: that of the comparison's vehicle N in run 0
    (``compare_run.vehicle_seed``); a one-robot scenario is unchanged for every system id."""
    import numpy as np

    from robustloc.sim.compare_run import vehicle_seed
    from robustloc.sim.scenarios import load_scenario

    fleet = load_scenario(Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "fleet-3.toml")
    one = RoverMotion(PRESETS["paper-2016"], seed=7)

    def draws(ss):   # from a fresh copy: spawning children advances a SeedSequence
        return [g.random(4).tolist() for g in noise_streams(np.random.SeedSequence(ss.entropy))[:2]]

    firsts = {v: draws(RoverMotion(fleet, vehicle=v, seed=7).seed_sequence) for v in (1, 2, 3)}
    assert firsts[1] == draws(one.seed_sequence) == draws(vehicle_seed(7, 0, 1))
    for v in (2, 3):
        assert firsts[v] == draws(vehicle_seed(7, 0, v)) and firsts[v] != firsts[1]
    assert firsts[2] != firsts[3]
    assert RoverMotion(fleet, vehicle=2, seed=7).seed == 7
    again = RoverMotion(fleet, vehicle=3)          # fresh entropy, and its printed seed reruns it
    assert draws(RoverMotion(fleet, vehicle=3, seed=again.seed).seed_sequence) == draws(again.seed_sequence)
    assert draws(RoverMotion(PRESETS["paper-2016"], vehicle=2, seed=7).seed_sequence) == draws(one.seed_sequence)
    assert np.isfinite(firsts[2][0]).all()


def test_a_rover_loop_that_fails_ends_the_sim_at_once_in_one_line(capsys, monkeypatch):
    """The rover's loop raising (here its telemetry) ends `robustloc sim` with one line and
    exit 1 at once; it used to keep the process up, silent, until --duration or a signal."""
    import time

    from robustloc.sim import telemetry

    real = telemetry.build

    def failing(mav, name, **kw):
        if name == "LOCAL_POSITION_NED":
            raise ValueError("injected telemetry fault")
        return real(mav, name, **kw)

    monkeypatch.setattr(telemetry, "build", failing)
    t0 = time.monotonic()
    assert main(["sim", "--no-zenoh", "--udp", f"udpout:127.0.0.1:{free_port('udp')}", "--duration", "120"]) == 1
    assert time.monotonic() - t0 < 60
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "robustloc sim: error: vehicle 1: SITL rover loop failed: injected telemetry fault", err
