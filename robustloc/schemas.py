"""JSON Schemas (draft 2020-12) of every JSON payload on robustloc's Zenoh keys, and
``robustloc schemas --out DIR``, which writes them (``docs/schemas/`` holds the
committed ones; a test checks they are current).

The message schemas are generated from the frozen dataclasses of
:mod:`robustloc.bridges.messages` (field names, types, which are required) plus the
ranges and choices their constructors check (:data:`FIELD_RULES`, from the same
constants). The truth record and the service's replies are plain JSON objects; their
schemas live beside the code that writes them (:data:`robustloc.sim.rover.TRUTH_SCHEMA`, imported
when needed so that the message schemas load without the simulator,
:data:`robustloc.service.api.REPLY_SCHEMAS`, and the requests a client sends,
:data:`robustloc.service.api.REQUEST_SCHEMAS`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robustloc.bridges import messages as m
from robustloc.errors import ConfigError
from robustloc.service.api import REPLY_SCHEMAS, REQUEST_SCHEMAS

DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: what the constructors check beyond the types, per message type and field
FIELD_RULES: dict[str, dict[str, dict[str, Any]]] = {
    "bearing": {
        "vehicle": {"minimum": 0, "maximum": 255},
        "azimuth": {"minimum": -m.MAX_AZIMUTH, "maximum": m.MAX_AZIMUTH},
        "frame": {"enum": list(m.BEARING_FRAMES)},
        "sigma": {"minimum": m.MIN_SIGMA, "maximum": m.MAX_SIGMA},
        "seq": {"minimum": 0, "maximum": 2**63 - 1},
        "clock": {"enum": list(m.BEARING_CLOCKS)},
    },
}


def _type_schema(tp: Any) -> dict[str, Any]:
    """The JSON Schema of one Python type as the messages write it."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp is str:
        return {"type": "string"}
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        (one,) = inner
        return {"anyOf": [_type_schema(one), {"type": "null"}]} if len(inner) < len(args) else _type_schema(one)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0])}
        if len(set(args)) == 1:
            return {"type": "array", "items": _type_schema(args[0]), "minItems": len(args), "maxItems": len(args)}
        return {"type": "array", "prefixItems": [_type_schema(a) for a in args], "items": False,
                "minItems": len(args), "maxItems": len(args)}
    if origin in (Mapping, dict):
        out = {"type": "object", "additionalProperties": _type_schema(args[1])}
        if args[0] is int:   # integer keys (vehicle ids) are written as decimal strings
            out["propertyNames"] = {"pattern": "^[0-9]+$"}
        return out
    if dataclasses.is_dataclass(tp):
        return _object_schema(tp, {})
    raise TypeError(f"no JSON Schema for {tp!r}")


def _object_schema(cls: type, rules: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    required: list[str] = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        props[f.name] = {**_type_schema(tp), **rules.get(f.name, {})}
        optional = typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and not optional:
            required.append(f.name)
    return {"type": "object", "properties": props, "required": required}


def message_schema(cls: type) -> dict[str, Any]:
    """The schema of one message class of :mod:`robustloc.bridges.messages`. Unknown
    fields are allowed (a newer sender may add some, and decoding ignores them)."""
    body = _object_schema(cls, FIELD_RULES.get(cls.TYPE, {}))
    doc = cls.__doc__ or ""
    return {
        "$schema": DIALECT, "$id": f"robustloc/{cls.TYPE}.schema.json", "title": cls.__name__,
        "description": " ".join(doc.split()), "type": "object",
        "properties": {"type": {"const": cls.TYPE},
                       "schema": {"type": "integer", "minimum": 1, "maximum": m.SCHEMA_VERSION},
                       **body["properties"]},
        "required": ["type", "schema", *body["required"]],
    }


def all_schemas() -> dict[str, dict[str, Any]]:
    """File name -> schema, for every JSON payload (message types, truth, service requests
    and replies)."""
    try:
        from robustloc.sim.rover import TRUTH_SCHEMA
    except ModuleNotFoundError as exc:   # the simulator's camera: the demo extra
        raise ConfigError(f"the truth schema needs the simulator, which needs {exc.name}: "
                          "pip install 'robustloc[demo]'") from exc

    out = {f"{name}.schema.json": message_schema(cls) for name, cls in m.MESSAGE_TYPES.items()}
    plain = {"truth": TRUTH_SCHEMA, **{f"service-{n}": s for n, s in REPLY_SCHEMAS.items()},
             **{f"service-{n}": s for n, s in REQUEST_SCHEMAS.items()}}
    for name, schema in plain.items():
        out[f"{name}.schema.json"] = {"$schema": DIALECT, "$id": f"robustloc/{name}.schema.json", **schema}
    return out


def render(schema: Mapping[str, Any]) -> str:
    """The committed text of a schema: indented, keys in order, a final newline."""
    return json.dumps(schema, indent=2) + "\n"


def write_schemas(out: str | Path) -> list[Path]:
    """Write every schema into ``out`` (created if missing); the paths written."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        for name, schema in all_schemas().items():
            (out / name).write_text(render(schema))
            paths.append(out / name)
    except OSError as exc:
        raise ConfigError(f"cannot write schemas into {out}: {exc}") from exc
    return paths


def register(sub: Any) -> None:
    p = sub.add_parser("schemas")
    p.add_argument("--out", default="docs/schemas", help="directory (default docs/schemas)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for path in write_schemas(args.out):
        print(path)
    return 0
