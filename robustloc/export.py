"""``robustloc export JOURNAL --format csv|mcap|tum --out FILE``: a journal in formats other
tools read (docs/deployment.md#logs).

- ``csv``: one row per estimator update (:mod:`robustloc.service.export`).
- ``tum``: TUM trajectories (evo, the TUM RGB-D tools), one file per vehicle and one of
  the source estimate at the updates where it is observable (TUM cannot flag the placeholder
  estimates before), beside FILE (:func:`robustloc.service.export.write_tum`).
- ``mcap``: for Foxglove and the ``mcap`` tools; JSON messages, each channel with its
  JSON Schema (``jsonschema`` encoding, the schemas of ``docs/schemas/``), log time = the
  wall time the journal recorded: ``/estimate`` (the replayed estimates, as the service
  published them), ``/bearing``, ``/plan`` (with scores) and ``/odometry`` (the vehicles'
  telemetry the service turned into odometry), one message per journal event.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from robustloc.bridges.messages import SCHEMA_VERSION
from robustloc.errors import ConfigError
from robustloc.bridges import messages as m
from robustloc.schemas import DIALECT, message_schema
from robustloc.service.cli import warn_replayed
from robustloc.service.core import estimate_message
from robustloc.service.journal import check_creatable_dir, make_dir
from robustloc.service.export import (
    estimate_rows,
    refuse_existing,
    replay_journal,
    tum_paths,
    tum_trajectories,
    write_csv,
    write_tum,
)

FORMATS = ("csv", "mcap", "tum")

#: the journal's odometry event (service/vehicles.py), as the /odometry channel carries it
ODOMETRY_SCHEMA = {
    "$schema": DIALECT, "$id": "robustloc/odometry.schema.json", "title": "Odometry",
    "description": "One step of a vehicle's odometry from its telemetry: belief (x, y) m and displacement m, "
                   "world frame (x north, y east); heading rad from +x toward +y; time s, vehicle clock.",
    "type": "object", "required": ["vehicle", "time", "belief", "displacement", "heading"],
    "properties": {"vehicle": {"type": "integer"}, "time": {"type": "number"}, "heading": {"type": "number"},
                   "belief": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
                   "displacement": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}},
}


def register(sub: Any) -> None:
    p = sub.add_parser("export")
    p.add_argument("journal", help="journal file written by serve/demo")
    p.add_argument("--format", choices=FORMATS, required=True, help="csv, mcap or tum")
    p.add_argument("--out", required=True, help="file to write (not a folder), its folder made if missing (tum: "
                                                "FILE-vehicle-<id>.tum and FILE-source.tum beside it, for --out "
                                                "FILE.tum; the source only at updates where it is observable)")
    p.add_argument("--config", help="service TOML file the journal was written with (noise model)")
    p.add_argument("--force", action="store_true", help="overwrite the output file(s) if they exist (else refused)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.out.endswith(("/", os.sep)) or Path(args.out).is_dir():   # Path("new/") is "new": a file, not the folder
        raise ConfigError(f"--out {args.out} is a folder: name the file to write in it "
                          f"(--out {Path(args.out) / ('run.' + args.format)})")
    folder = Path(args.out).parent   # made if missing, as every --out folder is, once the export can be written
    check_creatable_dir(folder, "--out folder")
    replayed = replay_journal(args.journal, args.config)
    warn_replayed(replayed, args.config, args.journal, "export")
    events, timed = replayed.events, replayed.timed
    refuse_existing(tum_paths(args.out, tum_trajectories(timed)).values() if args.format == "tum" else [args.out],
                    args.force)
    make_dir(folder, "--out folder")
    if args.format == "csv":
        write_csv(args.out, *estimate_rows(timed))
    elif args.format == "tum":
        written = write_tum(args.out, timed)
        for path in written:
            print(path)
        if "source" not in tum_trajectories(timed):
            print(f"{args.out}: no source file, the source was never observable")
    else:
        write_mcap(args.out, events, timed)
    if args.format == "tum":   # nothing is written at args.out itself: its files are named above
        print(f"{len(timed)} estimates from {len(events)} journal events, in {len(written)} TUM files")
    else:
        print(f"{args.out}: {len(timed)} estimates from {len(events)} journal events")
    return 0


def mcap_messages(events: list, timed: list) -> list[tuple[str, float, dict[str, Any]]]:
    """(channel, wall time s, JSON object) of every message of the MCAP, in log-time order."""
    out: list[tuple[str, float, dict[str, Any]]] = []
    for ev in events:
        if ev.kind in ("bearing", "plan"):
            out.append((ev.kind, ev.wall, {**ev.payload, "type": ev.kind, "schema": SCHEMA_VERSION}))
        elif ev.kind == "odometry":
            out.append(("odometry", ev.wall, dict(ev.payload)))
    for wall, snap in timed:
        e = estimate_message(snap, wall)
        out.append(("estimate", wall, json.loads(e.to_bytes())))
    out.sort(key=lambda m: m[1])   # stable: an update's estimate after the events journaled with it
    return out


def write_mcap(path: str | Path, events: list, timed: list) -> None:
    """The MCAP file of a journal (see the module docstring)."""
    try:
        from mcap.writer import Writer
    except ImportError as exc:
        raise ConfigError("export --format mcap needs the mcap package: pip install 'robustloc[export]'") from exc
    schemas = {topic: message_schema(m.MESSAGE_TYPES[topic]) for topic in ("estimate", "bearing", "plan")}
    schemas["odometry"] = ODOMETRY_SCHEMA
    try:
        with Path(path).open("wb") as fh:
            writer = Writer(fh)
            writer.start(profile="", library="robustloc")
            channels = {}
            for topic in ("estimate", "bearing", "plan", "odometry"):
                sid = writer.register_schema(name=schemas[topic]["title"], encoding="jsonschema",
                                             data=json.dumps(schemas[topic]).encode())
                channels[topic] = writer.register_channel(topic=f"/{topic}", message_encoding="json", schema_id=sid)
            for seq, (topic, wall, obj) in enumerate(mcap_messages(events, timed)):
                ns = int(wall * 1e9)
                writer.add_message(channel_id=channels[topic], log_time=ns, publish_time=ns, sequence=seq,
                                   data=json.dumps(obj, separators=(",", ":")).encode())
            writer.finish()
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc}") from exc
