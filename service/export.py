"""Estimates of a journal as a table (``robustloc export JOURNAL --format csv``), for
spreadsheets, pandas and plotting tools.

One row per estimator update, from the replay (the same estimates the live run
published): the journal's wall time of the update, the source and its full 2x2 marginal
covariance, sqrt of its largest eigenvalue, and every vehicle's estimated pose
(``vehicle_<id>_x``/``_y`` m, ``_theta`` rad, world frame: x north, y east, angles from
+x toward +y). Empty cells where a value does not exist yet (no source before it is
observable, no pose before a vehicle's first).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from robustloc.errors import ConfigError
from robustloc.graphs.criteria import covariance_criteria
from robustloc.graphs.estimator import EstimateSnapshot
from robustloc.service.config import load_config
from robustloc.service.journal import JournalEvent, open_existing
from robustloc.service.recovery import journaled_estimator_config, replay_timed

COLUMNS = ("update", "wall_time", "bearings", "observable", "source_x", "source_y",
           "cov_xx", "cov_xy", "cov_yy", "sigma_max", "reason")


def replay_journal(journal: str | Path, config: str | Path | None = None, *, allow_unknown: bool = False,
                   ) -> tuple[list[JournalEvent], list[tuple[float | None, EstimateSnapshot]]]:
    """A journal's events and its replayed ``(wall, snapshot)`` pairs, with the graph the
    live run built (its journaled estimator, lag and scenario; ``config`` for the rest;
    ``allow_unknown``: unknown keys in it are warnings, as load_config)."""
    cfg = load_config(config, {"journal": str(journal)}, allow_unknown=allow_unknown)
    with open_existing(journal) as j:
        events = list(j.events())
    _est, timed = replay_timed(events, journaled_estimator_config(events, cfg))
    return events, timed


def sigma_max(cov: Any) -> float | None:
    """sqrt of the largest eigenvalue of a 2x2 covariance, m (None without one)."""
    return None if cov is None else float(covariance_criteria(cov)["e"])


def estimate_rows(timed: Sequence[tuple[float | None, EstimateSnapshot]]) -> tuple[list[str], list[list[Any]]]:
    """Header and rows (see the module docstring) of replayed ``(wall, snapshot)`` pairs."""
    vehicles = sorted({v for _w, s in timed for v in s.poses})
    header = list(COLUMNS) + [f"vehicle_{v}_{c}" for v in vehicles for c in ("x", "y", "theta")]
    rows = []
    for wall, s in timed:
        src = ("", "") if s.source is None else tuple(float(c) for c in s.source)
        cov = ("", "", "") if s.source_cov is None else (
            float(s.source_cov[0][0]), float(s.source_cov[0][1]), float(s.source_cov[1][1]))
        sig = sigma_max(s.source_cov)
        row = [s.step, "" if wall is None else wall, s.bearings, int(bool(s.observable)), *src, *cov,
               "" if sig is None else sig, s.reason]
        for v in vehicles:
            row += list(s.poses[v]) if v in s.poses else ["", "", ""]
        rows.append(row)
    return header, rows


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """Write ``rows`` under ``header`` to ``path`` (ConfigError if it cannot be written)."""
    try:
        with Path(path).open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc}") from exc
