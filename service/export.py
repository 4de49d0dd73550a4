"""Estimates of a journal as a table (``robustloc export JOURNAL --format csv``), for
spreadsheets, pandas and plotting tools, and as TUM trajectories (``--format tum``).

One row per estimator update, from the replay (the same estimates the live run
published): the journal's wall time of the update, the source and its full 2x2 marginal
covariance, sqrt of its largest eigenvalue, and every vehicle's estimated pose
(``vehicle_<id>_x``/``_y`` m, ``_theta`` rad, world frame: x north, y east, angles from
+x toward +y). Empty cells where a value does not exist yet (no source before it is
observable, no pose before a vehicle's first).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from robustloc.errors import ConfigError
from robustloc.graphs.criteria import covariance_criteria
from robustloc.graphs.estimator import EstimateSnapshot
from robustloc.graphs.mission import MissionModel
from robustloc.service.config import load_config
from robustloc.service.journal import JournalEvent, open_existing
from robustloc.service.recovery import journaled_estimator_config, overridden_settings, replay_timed

COLUMNS = ("update", "wall_time", "bearings", "observable", "source_x", "source_y",
           "cov_xx", "cov_xy", "cov_yy", "sigma_max", "reason")


class Replayed(NamedTuple):
    """A journal replayed (:func:`replay_journal`)."""

    events: list[JournalEvent]
    #: ``(wall, snapshot)`` of every update, wall = the Unix time the journal recorded it at
    timed: list[tuple[float | None, EstimateSnapshot]]
    #: the settings ``config`` asked for that the journal's recorded ones override: key ->
    #: (asked, recorded), as text (service.recovery.overridden_settings, as a restart has them)
    overridden: dict[str, tuple[str, str]]
    #: the mission model the graph was rebuilt with (the journal's recorded one)
    mission: MissionModel


def replay_journal(journal: str | Path, config: str | Path | None = None, *, allow_unknown: bool = False,
                   ) -> Replayed:
    """A journal's events and its replayed ``(wall, snapshot)`` pairs, with the graph the
    live run built (its journaled estimator, lag and the scenario's contents as they were,
    wherever this runs and whatever the file says now; ``config`` for the rest;
    ``allow_unknown``: unknown keys in it are warnings, as load_config), and what of
    ``config`` the journal overrode. A journal recorded with a heading bound past
    MAX_HEADING_BOUND_DEG is replayed as it ran (``Replayed.mission``: the caller warns)."""
    cfg = load_config(config, {"journal": str(journal)}, allow_unknown=allow_unknown)
    with open_existing(journal) as j:
        events = list(j.events())
    built = journaled_estimator_config(events, cfg, where=f"journal {journal}", read_only=True)
    _est, timed = replay_timed(events, built)
    return Replayed(events, timed, overridden_settings(cfg, built), built.mission())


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
        known = s.known_cov
        cov = ("", "", "") if known is None else (float(known[0][0]), float(known[0][1]), float(known[1][1]))
        sig = sigma_max(known)
        row = [s.step, "" if wall is None else wall, s.bearings, int(bool(s.observable)), *src, *cov,
               "" if sig is None else sig, s.reason]
        for v in vehicles:
            row += list(s.poses[v]) if v in s.poses else ["", "", ""]
        rows.append(row)
    return header, rows


def refuse_existing(paths: Iterable[str | Path], force: bool = False) -> None:
    """ConfigError naming the first of ``paths`` that exists, unless ``force`` (an export
    overwrites a file only when asked, as ``--foxglove-record`` refuses one)."""
    if force:
        return
    for p in paths:
        if os.path.lexists(p):
            raise ConfigError(f"{p} exists: give --force to overwrite it (nothing written)")


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """Write ``rows`` under ``header`` to ``path`` (ConfigError if it cannot be written)."""
    try:
        with Path(path).open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc}") from exc


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation by ``theta`` rad about the frame's z axis (in
    LOCAL_NED, z down: from +x north toward +y east, the heading convention)."""
    return 0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0)


def tum_trajectories(timed: Sequence[tuple[float | None, EstimateSnapshot]]
                     ) -> dict[str, list[tuple[float, ...]]]:
    """TUM rows ``(t, tx, ty, tz, qx, qy, qz, qw)`` of replayed ``(wall, snapshot)`` pairs:
    ``"vehicle-<id>"`` the estimated pose of each vehicle at every update, ``"source"`` the
    source estimate (identity orientation) at every update where it is observable (the CSV's
    observable = 1; TUM has no field to flag the placeholder estimates before, so they are
    left out; no ``"source"`` when it never was). t: the journal's
    wall time of the update, s since the epoch; positions m in LOCAL_NED (x north, y east,
    z 0). Timestamps strictly increase: an update journaled at the same wall time as the
    previous one replaces it."""
    out: dict[str, list[tuple[float, ...]]] = {}

    def add(name: str, row: tuple[float, ...]) -> None:
        rows = out.setdefault(name, [])
        if rows and rows[-1][0] >= row[0]:
            rows.pop()
        rows.append(row)

    for wall, s in timed:
        if wall is None:
            continue
        for v in sorted(s.poses):
            x, y, theta = (float(c) for c in s.poses[v])
            add(f"vehicle-{v}", (float(wall), x, y, 0.0, *yaw_quaternion(theta)))
        if s.source is not None and s.observable:
            add("source", (float(wall), float(s.source[0]), float(s.source[1]), 0.0, 0.0, 0.0, 0.0, 1.0))
    return out


def tum_paths(out: str | Path, names: Iterable[str]) -> dict[str, Path]:
    """Where each trajectory of ``--out FILE`` goes: ``<stem>-<name><suffix>`` beside FILE
    (``traj.tum`` -> ``traj-vehicle-1.tum``, ``traj-source.tum``)."""
    p = Path(out)
    return {n: p.with_name(f"{p.stem}-{n}{p.suffix or '.tum'}") for n in names}


def write_tum(out: str | Path, timed: Sequence[tuple[float | None, EstimateSnapshot]]) -> list[Path]:
    """Write the TUM trajectories (:func:`tum_trajectories`) of ``timed`` next to ``out``
    (:func:`tum_paths`), one ``timestamp tx ty tz qx qy qz qw`` line per pose, with a
    ``#`` header line; the paths written."""
    trajectories = tum_trajectories(timed)
    written = []
    for name, path in tum_paths(out, trajectories).items():
        try:
            with path.open("w") as fh:
                fh.write("# timestamp tx ty tz qx qy qz qw\n")
                for row in trajectories[name]:
                    fh.write(f"{row[0]:.6f} " + " ".join(repr(c) for c in row[1:]) + "\n")
        except OSError as exc:
            raise ConfigError(f"cannot write {path}: {exc}") from exc
        written.append(path)
    return written
