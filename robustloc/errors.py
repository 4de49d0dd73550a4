"""One exception root for the whole project (STYLE §5).

Every error robustloc raises on purpose derives from :class:`RobustlocError`; the CLI
turns it into one line on stderr and exit code 1. Subpackages subclass the families
below rather than inventing new roots.
"""

from __future__ import annotations

import datetime
import math


class RobustlocError(Exception):
    """Root of every error robustloc raises on purpose."""


class InputError(RobustlocError, ValueError):
    """A value handed to robustloc is malformed, non-finite or out of range.

    The object that refused it is left unchanged.
    """


class ObservabilityError(RobustlocError):
    """The source (or another variable) is not yet constrained by the measurements."""


class EstimationError(RobustlocError):
    """The solver failed; ``variable`` names the unconstrained key when GTSAM says so;
    ``indeterminate`` when GTSAM called the linear system indeterminate."""

    def __init__(self, message: str, variable: str | None = None, indeterminate: bool = False) -> None:
        super().__init__(message)
        self.variable = variable
        self.indeterminate = indeterminate


class ConfigError(RobustlocError):
    """A configuration file or value is invalid."""


class UsageError(ConfigError):
    """A command line its parser refused (an unknown flag, a value of the wrong type);
    ``prog`` names the command (``robustloc demo``)."""

    def __init__(self, message: str, prog: str) -> None:
        super().__init__(message)
        self.prog = prog


class WireError(RobustlocError):
    """A message on the wire (JSON payload, MAVLink frame) cannot be decoded."""


class SecurityError(RobustlocError):
    """A key file, signature or access rule refused an operation."""


class StorageError(RobustlocError):
    """The project's own storage (the journal, the estimator's history file) could not be
    written or read back: a service must fail-stop, not treat it as a refused input."""


class TransportError(RobustlocError):
    """A Zenoh session, socket or link could not be opened or used."""


#: characters of a foreign value an error message shows; the rest is elided, its length said
SHOWN_CHARS = 64
#: characters of a refusal's reason kept (diagnostics, health, a request's error reply)
REASON_CHARS = 400


def shown(value: object, limit: int = SHOWN_CHARS) -> str:
    """``repr(value)`` for an error message: one line (a string's newlines escaped) of at
    most ``limit`` characters and a note of the whole length, so that a value of any
    size a sender chose (a 60 KB criterion, a 4 000-digit vehicle) is named, not echoed."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def one_line(text: str, limit: int = REASON_CHARS) -> str:
    """``text`` as one line of at most ``limit`` characters (newlines escaped, the rest
    elided with its length): the form every refusal's reason is kept and sent in."""
    text = text.replace("\r", "\\r").replace("\n", "\\n")
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def kind_text(value: object, json: bool = False) -> str:
    """A value of the wrong type as a type error names it: its kind in the words of the TOML
    and JSON files it comes from, then the value (:func:`shown`): "the string '1'", "the
    boolean true", "the number 2.5", "the list [1, 2]", "the table {'a': 1}" (``json``: "the
    object {'a': 1}", as a wire message's JSON names it), "null", "the date-time 1979-05-27"
    (TOML's dates and times), so that ``step = "1"`` is refused as "step must be a number,
    got the string '1'", not as a number out of range."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {'true' if value else 'false'}"
    if isinstance(value, str):
        return f"the string {shown(value)}"
    if isinstance(value, (int, float)):
        return f"the number {shown(value)}"
    if isinstance(value, (list, tuple)):
        return f"the list {shown(list(value))}"
    if isinstance(value, dict):
        return f"the {'object' if json else 'table'} {shown(value)}"
    if isinstance(value, (datetime.date, datetime.time)):
        return f"the date-time {value.isoformat()}"
    return f"{shown(value)}, of type {type(value).__name__}"


def refused_text(value: object, expected: type | tuple[type, ...], json: bool = False) -> str:
    """A refused value as its error names it: :func:`shown` when it is of the ``expected``
    type (a wrong value: "got 'normal'", "got -3"), :func:`kind_text` (``json`` as there) when
    not (a wrong type: "got the number 1"); a boolean is never of a numeric type here."""
    numeric = isinstance(value, bool) and not (isinstance(expected, type) and issubclass(expected, bool))
    return shown(value) if isinstance(value, expected) and not numeric else kind_text(value, json)


def unique_names(pairs: list[tuple[str, object]]) -> dict[str, object]:
    """A JSON object's ``object_pairs_hook`` (``json.JSONDecoder(object_pairs_hook=...)``):
    the object as a dict, InputError when a name repeats (``{"azimuth": 0.3, "azimuth":
    2.0}``): which of two values is meant is the sender's to say, not the last one's to win.
    The requests on the queryables and the messages of robustloc.bridges.messages are decoded
    with it."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise InputError(f"key {shown(dup)} appears more than once")
    return obj


def float_as_written(text: str) -> float:
    """A JSON number literal as a float (``json.JSONDecoder(parse_float=...)``), InputError
    when the float is not the number written: past a float's range (``1e400``, read as inf)
    or not zero below it (``1e-400``, read as 0, which for ``step`` or ``covariance_budget``
    means another thing: the scenario's step, no budget). The requests on the queryables and
    ``robustloc client config set`` read their numbers with it."""
    value = float(text)
    if math.isinf(value):
        raise InputError(f"number {shown(text)} is beyond a float's range")
    if value == 0.0 and any(c in "123456789" for c in text.lower().partition("e")[0]):
        raise InputError(f"number {shown(text)} is below a float's range (it would be read as 0)")
    return value


def number_as_float(value: int | float) -> float:
    """A JSON number as a float: JSON has one kind of number, and ``10**400`` written out
    in digits is read as a Python int no float holds (``float()`` raises OverflowError, as
    ``1e400`` would be inf). InputError for such an integer, naming it."""
    try:
        return float(value)
    except OverflowError:
        raise InputError(f"number {shown(value)} is beyond a float's range") from None
