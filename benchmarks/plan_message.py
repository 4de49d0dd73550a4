"""What carrying the scored grid costs a plan message: building and encoding one Plan with
``plan_candidates`` N headings and scores, at the bound the service accepts
(MAX_SHOWN_CANDIDATES, one a degree) and at the planner's own bound (MAX_CANDIDATES).

    python benchmarks/plan_message.py [--rounds 20]

Prints one JSON line: ``encode_ms_<N>`` (p50 of the rounds) and ``bytes_<N>`` for each N,
and ``ratio`` = encode_ms at MAX_CANDIDATES / at MAX_SHOWN_CANDIDATES, side by side in one run.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

from robustloc.bridges.messages import Plan
from robustloc.service.config import MAX_CANDIDATES, MAX_SHOWN_CANDIDATES


def encode_ms(n: int) -> tuple[float, int]:
    grid = tuple(2 * math.pi * i / n for i in range(n))
    t0 = time.perf_counter()
    b = Plan(vehicle=1, step=1, heading=0.1, target=(1.0, 2.0, 0.0), criterion="posterior-d", score=1.0,
             time=0.0, candidates=grid, candidate_scores=grid).to_bytes()
    return 1e3 * (time.perf_counter() - t0), len(b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args()
    times: dict[int, list[float]] = {MAX_SHOWN_CANDIDATES: [], MAX_CANDIDATES: []}
    size = {}
    for _ in range(args.rounds):   # interleaved: both sides see the same machine
        for n in times:
            ms, size[n] = encode_ms(n)
            times[n].append(ms)
    out = {}
    for n, ts in times.items():
        out[f"encode_ms_{n}"] = round(statistics.median(ts), 3)
        out[f"bytes_{n}"] = size[n]
    out["ratio"] = round(out[f"encode_ms_{MAX_CANDIDATES}"] / out[f"encode_ms_{MAX_SHOWN_CANDIDATES}"], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
