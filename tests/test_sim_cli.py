"""`robustloc sim`'s start line: the seed of a run, so that `--seed` reruns it."""

from __future__ import annotations

import re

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
