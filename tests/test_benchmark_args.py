"""A benchmark's command line refuses what it cannot measure in one line, before any work."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.parametrize("args", [["--steps", "30"], ["--runs", "0"]])
def test_fig1b_refuses_a_run_without_its_checkpoints(args):
    # the figure's checkpoints are steps 40, 80 and the last: fewer steps used to end in an IndexError
    p = subprocess.run([sys.executable, str(BENCHMARKS / "fig1b.py"), *args], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("fig1b.py: error: --steps must be at least 80") and "Traceback" not in p.stderr
