"""benchmarks/loop.py end to end, a few steps: the service, its skeleton with and without
the journal, and the cold timing of the target, each printing its JSON figures."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

LOOP = Path(__file__).resolve().parents[1] / "benchmarks" / "loop.py"


def _figures(*args: str) -> dict:
    p = subprocess.run([sys.executable, str(LOOP), *args], capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_the_loop_and_its_floor_print_their_figures():
    out = _figures("--steps", "12", "--warmup", "3", "--no-hog", "--floor", "--floor-no-journal")
    for key in ("overhead_p50_ms", "ping_p50_ms", "floor_overhead_p50_ms", "floor_ping_p50_ms",
                "floor_no_journal_overhead_p50_ms", "floor_vs_ping", "floor_no_journal_vs_ping"):
        assert math.isfinite(out[key]), key
    assert out["ping_p50_ms"] > 0 and out["floor_ping_p50_ms"] > 0 and out["floor_no_journal_ping_p50_ms"] > 0
    assert out["floor_compute_ms"] > 0 and set(out["floor_parts_p50_ms"]) == {
        "transport beyond the ping", "input -> worker", "journal tail", "target packed + handed to Zenoh"}


def test_the_targets_cold_timing_packs_pymavlinks_frames():
    out = _figures("--target-cold", "5")
    assert out["target_frames_same"] is True
    assert out["target_service_cold_us"] > 0 and out["target_pymavlink_cold_us"] > 0
