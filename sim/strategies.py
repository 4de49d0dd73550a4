"""The comparison's strategies: the decision rules of :mod:`robustloc.graphs.policy` by name.

A strategy *is* a rule (``graphs.policy.next_heading``), the same one the service runs;
this module only lists and parses the names the comparison runs. The baselines'
``circle`` is given the scenario's true initial range as its radius by the comparison's
runner (an oracle parameter: the robot would circle the source at its initial range if the
first bearing were exact). The compare-only :data:`robustloc.sim.oracle.ORACLES` (rules that
know the true source) are strategies too, never in the default list.
"""

from __future__ import annotations

from robustloc.errors import ConfigError, InputError
from robustloc.graphs.policy import RULES, canonical_rule_name, parse_rule
from robustloc.sim.oracle import is_oracle

#: Every strategy of the default comparison, in the order tables and figures list them.
STRATEGIES: tuple[str, ...] = RULES


def parse_strategies(text: str | None) -> tuple[str, ...]:
    """``"a,b"`` -> ("a", "b") in the order given (canonical rule names); None/""/"all" ->
    the default list. Unknown names -> ConfigError."""
    if text is None or str(text).strip() in ("", "all"):
        return STRATEGIES
    names = []
    for t in str(text).split(","):
        if t.strip() and is_oracle(t.strip().lower()):
            names.append(t.strip().lower())
        elif t.strip():
            try:
                names.append(canonical_rule_name(t))
            except InputError as exc:
                raise ConfigError(str(exc)) from None
    if len(set(names)) != len(names):
        raise ConfigError(f"strategy listed twice in {text!r}")
    return tuple(names)


def family(name: str) -> str:
    """"identification" / "uncertainty" / "posterior" / "lookahead" / "expected" / "adaptive" / "paper"
    / "baseline" / "oracle"."""
    return "oracle" if is_oracle(name) else parse_rule(name).family
