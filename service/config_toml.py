"""A :class:`ServiceConfig` written as the ``service.toml`` that :func:`load_config`
reads back: ``[service]`` keys, then ``[zenoh]`` keys without their ``zenoh_`` prefix,
each with the comment it has in :class:`ServiceConfig` (``robustloc serve
--print-config``; ``service/examples/service.toml`` is its output for the defaults).
"""

from __future__ import annotations

import inspect
import json
import re
from typing import Any

from robustloc.service.config import ZENOH_KEYS, ServiceConfig, setting_names, zenoh_field

HEADER = """\
# robustloc serve --config service.toml
# Every key has a default (these values); keep only the ones you change. Command-line
# flags override the file. Keys: docs/configuration.md. Written by
# `robustloc serve --print-config`.
"""

#: what the Zenoh keys mean (ServiceConfig names them without a comment of its own)
ZENOH_NOTES = {
    "mode": "peer | client | router",
    "listen": "locators this session listens on, e.g. [\"tcp/0.0.0.0:7447\"]",
    "connect": "locators it connects to, e.g. [\"tcp/192.168.1.10:7447\"]",
}

_FIELD_COMMENT = re.compile(r"^\s+(\w+):[^#]*#\s*(.+)$")


def field_comments() -> dict[str, str]:
    """Field name -> the comment beside it in ServiceConfig's source ({} without source)."""
    try:
        source = inspect.getsource(ServiceConfig)
    except (OSError, TypeError):
        return {}
    return {m.group(1): m.group(2).strip() for line in source.splitlines() if (m := _FIELD_COMMENT.match(line))}


def _value(v: Any) -> str:
    """A TOML value: JSON's strings, numbers, booleans and arrays are TOML's too."""
    return json.dumps(list(v) if isinstance(v, tuple) else v)


def to_toml(config: ServiceConfig) -> str:
    """``config`` as a commented service.toml (every key, in the dataclass's order)."""
    notes = field_comments()
    service, zenoh = ["[service]"], ["[zenoh]"]
    for key in setting_names():
        value = getattr(config, key)
        if key.startswith("zenoh_"):
            name = next(k for k in ZENOH_KEYS if zenoh_field(k) == key)
            note = notes.get(key) or ZENOH_NOTES.get(name, "")
            zenoh += [f"# {note}"] if note else []
            zenoh.append(f"{name} = {_value(value)}")
        else:
            service += [f"# {notes[key]}"] if key in notes else []
            service.append(f"{key} = {_value(value)}")
    return HEADER + "\n" + "\n".join(service) + "\n\n" + "\n".join(zenoh) + "\n"
