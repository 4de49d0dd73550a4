"""``robustloc compare --grid FILE``: strategies x scenarios in one run.

The grid file (TOML) names the scenarios and the strategies and the comparison's settings::

    strategies = ["identification-d", "expected-d", "oracle-d"]   # rule names, oracle-d allowed; "all" = the 19 rules
    scenarios = ["paper-2016", "student-t", "far-5x-paper", "scenarios/far-source.toml"]
    runs = 40                 # per strategy and scenario
    steps = 120               # optional: default each scenario's own run length
    seed = 0
    guard = false             # the trap guard of the uncertainty/posterior/lookahead families
    estimator = "graph"       # or "implicit"
    candidates = 360
    baseline = "identification-d"   # optional, one of the strategies; default identification-d if listed

A scenario is a preset (``sim.scenarios.PRESETS``), a case of the estimator grid
(``sim.scenarios.CASES``: the noise kinds and geometries that ``benchmarks/estimator_grid.py``
runs) or a .toml scenario file, relative to the grid file's folder. Each scenario's
comparison (:func:`robustloc.sim.compare.compare`) goes to ``OUT/<scenario>/``; then
``OUT/grid.md``, ``OUT/grid.json`` and ``OUT/grid.png`` hold one table and one figure: rows
scenario, columns strategy, each cell the paired median error ratio to the baseline at the
last step with its verdict, the divergent runs and the NEES (no baseline: the median error, no
grid.png). The scenario's name is its folder: one path component (``check_folder_name``), no
two alike but for letter case.

The command line fills what the file leaves out: ``--runs``, ``--steps``, ``--strategies``,
``--seed``, ``--estimator``, ``--candidates``, ``--baseline`` and ``--no-guard`` give their
keys (``sim.compare.GRID_FLAGS``) when the file has none, and are a ConfigError when the
file sets the key to another value; ``--scenario`` and ``--seeds`` are refused with a grid.
Every scenario's arguments and output folder are checked before the first run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from robustloc.errors import ConfigError, kind_text, refused_text
from robustloc.scenario_files import read_toml
from robustloc.sim.compare import (
    DEFAULT_CANDIDATES,
    ESTIMATORS,
    GRID_FILES,
    GRID_FLAGS,
    OUTPUT_FILES,
    CompareResult,
    check_output_dir,
    clear_previous_outputs,
    compare,
    compare_config,
    make_output_dir,
    named_strategies,
    stale_outputs,
)
from robustloc.sim.report import (ALPHA, AWARE_FAMILIES, REFERENCE, THIRTY_PERCENT, error_decimals, length_scale,
                                  runs_text, thirty_percent_claim, too_few_runs)
from robustloc.sim.scenarios import Scenario, check_folder_name, load_scenario
from robustloc.sim.stats import min_runs_for_significance
from robustloc.sim.strategies import family, parse_strategies

#: keys of a grid file
GRID_KEYS = ("strategies", "scenarios", "runs", "steps", "seed", "guard", "estimator", "candidates", "baseline")


@dataclass(frozen=True)
class Grid:
    """A grid file, validated: scenarios (loaded), strategy names and the comparison's settings."""

    scenarios: tuple[Scenario, ...]
    strategies: tuple[str, ...]
    runs: int = 40
    steps: int | None = None
    seed: int = 0
    guard: bool = True
    estimator: str = "graph"
    candidates: int = DEFAULT_CANDIDATES
    baseline: str | None = None     # None: identification-d when listed, else no pairing


def _same(key: str, a, b) -> bool:
    """Whether a grid key's value in the file (``a``) and on the command line (``b``) agree."""
    if key == "strategies":
        listed = isinstance(a, list) and all(isinstance(n, str) for n in a)
        return listed and named_strategies(",".join(a)) == named_strategies(",".join(b))
    if key == "baseline":
        return parse_strategies(a) == parse_strategies(b)
    return type(a) is type(b) and a == b


def load_grid(path: str | Path, overrides: dict | None = None) -> Grid:
    """Read and check a grid file (module docstring); ConfigError naming the file otherwise.

    ``overrides``: grid keys the command line gives (``sim.compare.GRID_FLAGS``): each fills
    a key the file leaves out; one the file sets to another value is a ConfigError naming
    the flag. A scenario's name must name its output folder
    (:func:`robustloc.sim.scenarios.check_folder_name`), and no two may be the same folder
    (names equal but for letter case count as the same, as on a case-insensitive disk)."""
    path = Path(path)
    data = read_toml(path, "grid file")
    unknown = sorted(set(data) - set(GRID_KEYS))
    if unknown:
        raise ConfigError(f"grid file {path}: unknown keys {', '.join(unknown)}; known: {', '.join(GRID_KEYS)}")
    try:
        for key, value in (overrides or {}).items():
            if key not in GRID_KEYS or key == "scenarios":
                raise ConfigError(f"{key} is not a setting the command line can give a grid")
            if key in data and not _same(key, data[key], value):
                flag = GRID_FLAGS[key]
                given = "" if key == "guard" else f" {','.join(value) if key == 'strategies' else value}"
                raise ConfigError(f"it sets {key} = {_toml(data[key])} and {flag}{given} says otherwise: set it in "
                                  f"one place (the grid file, or {flag} with {key} left out of the file)")
            data[key] = data.get(key, value)
    except ConfigError as exc:
        raise ConfigError(f"grid file {path}: {exc}") from None
    names = data.get("scenarios")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"grid file {path}: scenarios must be a non-empty list of names or .toml paths, "
                          f"got {kind_text(names)}")
    strategies = data.get("strategies")
    if not isinstance(strategies, list) or not strategies or not all(isinstance(n, str) and n.strip()
                                                                     for n in strategies):
        raise ConfigError(f"grid file {path}: strategies must be a non-empty list of rule names, "
                          f"got {kind_text(strategies)}")
    scenarios = []
    for n in names:
        where = str(path.parent / n) if n.endswith(".toml") else n
        try:
            scenarios.append(load_scenario(where))
        except ConfigError as exc:
            raise ConfigError(f"grid file {path}: {exc}") from None
        check_folder_name(scenarios[-1].name, f"grid file {path}: scenario {n}")
        if scenarios[-1].name.casefold() in {f.casefold() for f in OUTPUT_FILES}:
            raise ConfigError(f"grid file {path}: scenario {n}: its name {scenarios[-1].name!r} is one of the "
                              f"comparison's own output files ({', '.join(OUTPUT_FILES)}): give it another name")
    folders: dict[str, int] = {}
    for i, scn in enumerate(scenarios):
        first = folders.setdefault(scn.name.casefold(), i)
        if first != i:
            raise ConfigError(f"grid file {path}: scenarios {names[first]} and {names[i]} would share the output "
                              f"folder {scn.name!r}: give one of them another name")
    estimator = data.get("estimator", "graph")
    if estimator not in ESTIMATORS:
        raise ConfigError(f"grid file {path}: estimator must be one of {', '.join(ESTIMATORS)}, "
                          f"got {refused_text(estimator, str)}")
    guard = data.get("guard", True)
    if not isinstance(guard, bool):
        raise ConfigError(f"grid file {path}: guard must be true or false, got {kind_text(guard)}")
    for key in ("runs", "steps", "seed", "candidates"):
        v = data.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(f"grid file {path}: {key} must be an integer, got {kind_text(v)}")
    try:
        strategies = named_strategies(",".join(strategies))
        baseline = parse_strategies(data["baseline"])[0] if "baseline" in data else None
    except ConfigError as exc:
        raise ConfigError(f"grid file {path}: {exc}") from None
    if baseline is not None and baseline not in strategies:
        raise ConfigError(f"grid file {path}: baseline {baseline} is not among the strategies")
    baseline = baseline or (REFERENCE if REFERENCE in strategies else None)
    return Grid(tuple(scenarios), strategies, runs=data.get("runs", 40), steps=data.get("steps"),
                seed=data.get("seed", 0), guard=guard, estimator=estimator,
                candidates=data.get("candidates", DEFAULT_CANDIDATES), baseline=baseline)


def _toml(v) -> str:
    """A grid value as the file writes it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(v) if isinstance(v, str) else repr(v)


def _cell(summary: dict, name: str, baseline: str | None) -> dict:
    """One cell: the strategy's paired ratio to the baseline at the last step, divergent runs, NEES
    (verdict "baseline" for the baseline itself, "unpaired" for every strategy of a grid without one)."""
    last = summary["checkpoints"][-1]
    e = summary["strategies"][name]
    p = e.get("paired", {}).get(last)
    cell = {"median_error": e["median_error"][last], "divergent_runs": e["divergent_runs"], "nees": e["nees"],
            "planned_runs": e.get("planned_runs"),
            "ratio": None, "ratio_ci": [None, None], "verdict": "baseline" if name == baseline else "unpaired",
            "win_rate": None, "wilcoxon_p_holm": None}
    if p is not None:
        cell.update(ratio=p["median_ratio"], ratio_ci=p["median_ratio_ci"], verdict=p["verdict"],
                    win_rate=p["win_rate"], wilcoxon_p_holm=p["wilcoxon_p_holm"])
    for oracle, gaps in summary.get("oracles", {}).items():
        gap = gaps["error"].get(name, {}).get(last)
        if gap is not None:
            cell.setdefault("error_ratio_to_oracle", {})[oracle] = gap["median_ratio"]
    return cell


def _paired(cell: dict) -> dict:
    """A cell's paired statistics as :func:`robustloc.sim.report.thirty_percent_claim` reads them."""
    return {"median_ratio": cell["ratio"], "median_ratio_ci": cell["ratio_ci"], "verdict": cell["verdict"],
            "wilcoxon_p_holm": cell["wilcoxon_p_holm"]}


def grid_claims(table: dict, baseline: str | None, runs: int) -> dict:
    """Per scenario, the best uncertainty-aware rule (fewest divergent runs, then the smallest
    ratio) and whether it is significantly worse than the baseline; and, where the oracle is
    >= 30 % better (upper end of its ratio CI at or below 0.70, from
    :func:`~robustloc.sim.stats.min_runs_for_significance` runs), ``thirty_percent``: whether an
    uncertainty-aware rule is too, by the comparison's own rule
    (:func:`robustloc.sim.report.thirty_percent_claim`: a divergent run refutes a rule at any
    number of runs), its "holds" / "does not hold" / "not significant" / "not testable" in
    ``best_30_where_oracle_30`` as True / False / None. ``why`` (None when testable): why
    ``runs`` runs cannot make a verdict significant (:func:`robustloc.sim.report.too_few_runs`,
    Holm over the strategies paired)."""
    out = {}
    for scn, cells in table.items():
        aware = {s: c for s, c in cells.items() if family(s) in AWARE_FAMILIES and c["ratio"] is not None}
        if not aware:
            continue
        best = min(aware, key=lambda s: (aware[s]["divergent_runs"], aware[s]["ratio"]))
        b = aware[best]
        oracles = [s for s, c in cells.items() if family(s) == "oracle" and c["ratio"] is not None]
        # the oracle of the rules' own horizon when it ran, else the first one
        oracle = cells[min(oracles, key=lambda s: s != "oracle-d")] if oracles else None
        paired = sum(1 for c in cells.values() if c["ratio"] is not None)
        why = too_few_runs(runs, paired, ALPHA)
        entry = {"best": best, "ratio": b["ratio"], "ratio_ci": b["ratio_ci"], "verdict": b["verdict"],
                 "not_worse": b["verdict"] != "higher", "why": why}
        if oracle is not None:
            # a CI of a median is one from 6 runs (at 5 %): below, it cannot show the oracle's gain
            oracle_30 = (oracle["ratio_ci"][1] is not None and oracle["ratio_ci"][1] <= THIRTY_PERCENT
                         and runs >= min_runs_for_significance(ALPHA))
            entry.update(oracle=min(oracles, key=lambda s: s != "oracle-d"), oracle_ratio=oracle["ratio"],
                         oracle_30_percent=oracle_30, best_30_where_oracle_30=None)
            if oracle_30:
                claim = thirty_percent_claim({s: (_paired(c), c["divergent_runs"], c.get("planned_runs"))
                                              for s, c in aware.items()},
                                             ALPHA, runs, why)
                entry.update(thirty_percent=claim, best_30_where_oracle_30=claim["holds"])
        out[scn] = entry
    return out


def _f(v, nd=3):
    return "–" if v is None else f"{v:.{nd}f}"


def grid_markdown(result: dict, command: str) -> str:
    """grid.md: one table (rows scenario, columns strategy) and the per-scenario claims."""
    strategies, baseline = result["strategies"], result["baseline"]
    cell = (f"Cell: the paired median per-run error ratio to {baseline} at the last step [order-statistic "
            "95 % CI], **bold** when the verdict is significant (CI excludes 1 and Holm-adjusted Wilcoxon "
            "p < 0.05; ↓ lower error, ↑ higher), then divergent runs and the NEES (2 = consistent)."
            if baseline is not None else
            "No baseline among the strategies, so nothing is paired and there is no grid.png. Cell: the median "
            "error at the last step, then divergent runs and the NEES (2 = consistent).")
    lines = [f"# Criterion comparison grid — {len(result['table'])} scenarios x {len(strategies)} strategies", "",
             f"Command: `{command}`", "",
             (f"{runs_text(result['runs'])} per strategy and scenario, seed {result['seed']}, {result['estimator']} "
              f"estimator, trap guard {'on' if result['guard'] else 'off'}, {result['candidates']} candidate "
              f"headings; each scenario's full summary in its folder. {cell}"), "",
             "| scenario | " + " | ".join(strategies) + " |", "|---|" + "---|" * len(strategies)]
    for scn, cells in result["table"].items():
        row = []
        for s in strategies:
            c = cells[s]
            if c["ratio"] is None:
                # three significant digits (at least the scenario's scale's decimals, sim.report.metre_decimals):
                # a 5 cm geometry's 0.000502 m was 0.0005
                nd = error_decimals([c["median_error"]], result.get("length_scale", {}).get(scn, 1.0))
                txt = f"{'baseline, ' if s == baseline else ''}{_f(c['median_error'], nd)} m"
            else:
                txt = f"{_f(c['ratio'])} [{_f(c['ratio_ci'][0])}, {_f(c['ratio_ci'][1])}]"
                if c["verdict"] != "not significant":
                    txt = f"**{txt} {'↓' if c['verdict'] == 'lower' else '↑'}**"
            row.append(f"{txt}; {c['divergent_runs']} div; NEES {_f(c['nees'], 2)}")
        lines.append(f"| {scn} | " + " | ".join(row) + " |")
    if result["claims"]:
        lines += ["", "## Per scenario", "",
                  "Best = the uncertainty-aware rule with the fewest divergent runs, then the smallest ratio.", ""]
        for scn, c in result["claims"].items():
            text = (f"- {scn}: best {c['best']}, ratio {_f(c['ratio'])} [{_f(c['ratio_ci'][0])}, "
                    f"{_f(c['ratio_ci'][1])}] ({c['verdict']}); never significantly worse than {baseline}: "
                    + (f"**not testable** ({c['why']})" if c.get("why") else
                       f"**{'holds' if c['not_worse'] else 'does not hold'}**"))
            if "oracle_ratio" in c:
                text += f"; {c['oracle']} ratio {_f(c['oracle_ratio'])}"
                claim = c.get("thirty_percent")
                if claim is None:
                    text += (", the ≥ 30 % claim not testable either" if c.get("why") else
                             " (the oracle is not shown ≥ 30 % better here: its ratio CI reaches above 0.70)")
                else:
                    who = f" ({', '.join(claim['passing'])})" if claim["passing"] else ""
                    reason = f" ({claim['why']})" if claim.get("why") and claim["result"] != "holds" else ""
                    text += (f", the oracle is ≥ 30 % better and an uncertainty-aware rule is too: "
                             f"**{claim['result']}**{who}{reason}")
            lines.append(text + ".")
    lines.append("")
    return "\n".join(lines)


def compare_grid(path: str | Path, *, out: str | Path = "out/grid", jobs: int = 1, progress: bool = False,
                 figures: bool = True, command: str | None = None,
                 overrides: dict | None = None) -> tuple[dict, list[CompareResult]]:
    """Run every scenario of the grid file ``path`` (one :func:`compare` each, in ``out/<scenario>``)
    and write ``grid.md``, ``grid.json`` and (``figures``, and a baseline) ``grid.png`` to ``out``.

    ``overrides``: settings the command line gives (:func:`load_grid`). Every scenario's
    arguments and every output folder are checked before the first run; an earlier
    comparison's outputs in ``out`` are then removed (``sim.compare.clear_previous_outputs``)."""
    grid = load_grid(path, overrides)
    out = Path(out)
    cmd = command or f"robustloc compare --grid {path} --out {out}"
    settings = {"runs": grid.runs, "steps": grid.steps, "strategies": grid.strategies, "estimator": grid.estimator,
                "seed": grid.seed, "jobs": jobs, "guard": grid.guard, "candidates": grid.candidates,
                "baseline": grid.baseline}
    for scn in grid.scenarios:
        try:
            compare_config(scn, **settings)
        except ConfigError as exc:
            raise ConfigError(f"grid file {path}: scenario {scn.name}: {exc}") from None
        check_output_dir(out / scn.name)
    stale = stale_outputs(out, tuple(scn.name for scn in grid.scenarios))
    make_output_dir(out, clear=False)      # the earlier outputs stay until these runs are done
    results = []
    for scn in grid.scenarios:
        results.append(compare(scn, out=out / scn.name, progress=progress, figures=figures,
                               command=f"{cmd}  [scenario {scn.name}]", **settings))
    clear_previous_outputs(out, stale)
    table = {r.summary["scenario"]: {s: _cell(r.summary, s, grid.baseline) for s in grid.strategies} for r in results}
    result = {"strategies": list(grid.strategies), "baseline": grid.baseline, "runs": grid.runs, "seed": grid.seed,
              "estimator": grid.estimator, "guard": grid.guard, "candidates": grid.candidates,
              "steps": {r.summary["scenario"]: r.summary["steps"] for r in results},
              "length_scale": {r.summary["scenario"]: length_scale(r.summary["initial_range"], r.summary["step"])
                               for r in results},
              "table": table, "claims": grid_claims(table, grid.baseline, grid.runs)}
    grid_json, grid_md, grid_png = (out / n for n in GRID_FILES)
    grid_json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    grid_md.write_text(grid_markdown(result, cmd), encoding="utf-8")
    if figures and grid.baseline is not None:
        from robustloc.sim.plots import grid_figure, save_figure

        save_figure(grid_figure(result, cmd), grid_png)
    return result, results


__all__ = ["GRID_KEYS", "Grid", "compare_grid", "grid_claims", "grid_markdown", "load_grid"]
