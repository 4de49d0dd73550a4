"""``robustloc compare``: Monte Carlo comparison of design criteria (paper §3.3, Fig. 1).

Runs every (strategy, run) of a scenario in-process on ``robustloc.graphs`` with the
simulated robot of :mod:`robustloc.sim.compare_run`, then writes to ``--out``:

- ``runs.csv``: one row per (strategy, run, step) (columns: ``compare_run.COLUMNS``; m, rad);
  the same arguments give byte-identical files (explicit seeds, fixed merge order); with a
  fleet (a scenario with ``vehicles``) its robot columns are vehicle 1's, and ``paths.csv``
  holds every vehicle's, one row per (strategy, run, step, vehicle) (``compare_run.PATH_COLUMNS``);
- ``summary.json`` / ``summary.md``: statistics, each strategy paired run by run against a
  baseline (identification-d by default: every strategy gets the same noise in run i), and
  the paper's claims checked, from :mod:`robustloc.sim.report`;
- ``trajectories.png``, ``error.png``, ``paired.png``, ``crlb.png``: :mod:`robustloc.sim.plots`.

``--seeds`` runs one comparison per seed side by side; ``--grid FILE`` one per scenario of a
grid file (:mod:`robustloc.sim.grid`).

A reused ``--out`` never mixes runs: the output folder is checked before any run
(:func:`check_output_dir`), and the files an earlier comparison wrote there
(:func:`previous_outputs`: the tool's own names, its ``seed-N`` and grid scenario folders) are
removed before this one's are written; nothing else in the folder is touched.

This module is the runner and the CLI: configuration, the (parallel) runs, runs.csv,
and the order in which the files are written.

Parallelism: ``jobs`` worker processes (``spawn``); tasks are submitted and merged in
(strategy, run) order, so the output does not depend on ``jobs``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from robustloc.errors import ConfigError, refused_text
from robustloc.graphs.planner import kernel_loaded
from robustloc.graphs.records import COVARIANCE_SCALES
from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunResult, RunSpec, simulate_run
from robustloc.sim.oracle import ORACLES
from robustloc.sim.plots import FIGURE_NAMES, write_figures
from robustloc.sim.report import REFERENCE, arrays, gate_restart_text, markdown, seeds_markdown, summarise
from robustloc.sim.scenarios import PRESETS, RUNNABLE_CASES, Scenario, load_scenario
from robustloc.sim.stats import MIN_CI_RUNS
from robustloc.sim.strategies import STRATEGIES, parse_strategies

log = logging.getLogger(__name__)

ESTIMATORS = ("graph", "implicit")
#: ``robustloc compare``'s runs per strategy and candidate headings when not given
DEFAULT_RUNS, DEFAULT_CANDIDATES = 200, 360


#: upper bounds of a comparison's counts, checked before anything is built: the task list
#: holds strategies x runs entries (--runs 10^11 took a GB in 15 s), a run's records grow with
#: its steps, and each job is a spawned process
MAX_ARGS = {"runs": 100_000, "steps": 100_000, "jobs": 256}
MAX_WHY = {"runs": "100 000 runs a strategy are weeks of CPU", "steps": "a run's records grow with its steps",
           "jobs": "each job is a process of its own"}


@dataclass(frozen=True)
class CompareConfig:
    """Arguments of one comparison (the CLI flags, validated)."""

    scenario: Scenario
    strategies: tuple[str, ...]
    runs: int
    steps: int
    estimator: str = "graph"
    seed: int = 0
    jobs: int = 1
    guard: bool = True
    candidates: int = DEFAULT_CANDIDATES
    #: the rule every strategy is paired against; None: identification-d when it is among the
    #: strategies, else no pairing (summary.json's ``baseline`` is then null)
    baseline: str | None = None
    #: the estimator's published source covariance (graphs.records.COVARIANCE_SCALES)
    covariance_scale: str = "model"

    def __post_init__(self) -> None:
        why = {"steps": " in a comparison (--steps, else the scenario's steps: it reports at steps/3, 2 steps/3 and steps)"}
        for name, lo in (("runs", 1), ("steps", 3), ("jobs", 1), ("candidates", 3)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}{why.get(name, '')}, "
                                  f"got {refused_text(v, (int, float))}")
            if name in MAX_ARGS and v > MAX_ARGS[name]:
                raise ConfigError(f"{name} must be at most {MAX_ARGS[name]}, got {v!r}: {MAX_WHY[name]}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {refused_text(self.seed, (int, float))}")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {self.estimator!r}; use graph or implicit")
        if self.covariance_scale not in COVARIANCE_SCALES:
            raise ConfigError(f"unknown covariance scale {self.covariance_scale!r}; use {' or '.join(COVARIANCE_SCALES)}")
        if not self.strategies:
            raise ConfigError("no strategy selected")
        parse_strategies(",".join(self.strategies))
        if self.baseline is None:
            object.__setattr__(self, "baseline", REFERENCE if REFERENCE in self.strategies else None)
        elif parse_strategies(self.baseline) != (self.baseline,):
            raise ConfigError(f"baseline must be a canonical rule name, got {self.baseline!r}")
        elif self.baseline not in self.strategies:
            raise ConfigError(f"baseline {self.baseline} is not among the strategies ({', '.join(self.strategies)}): "
                              "add it to --strategies")

    def specs(self) -> list[RunSpec]:
        """Every (strategy, run) task, in merge order."""
        return [RunSpec(self.scenario, s, self.estimator, i, self.seed, self.steps, self.guard, self.candidates,
                        covariance_scale=self.covariance_scale)
                for s in self.strategies for i in range(self.runs)]


@dataclass(frozen=True)
class CompareResult:
    """What :func:`compare` produced: output paths, the summary dict, wall time (s)."""

    out: Path
    csv_path: Path
    summary: dict
    wall_seconds: float
    figures: tuple[Path, ...]


# ----------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------

def _worker_init(log_level: int = logging.NOTSET) -> None:
    # tiny matrices: BLAS threads only contend with the other worker
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    # a spawned worker starts unconfigured: the parent's threshold for the project's log
    # (``--quiet``: ERROR) keeps its warnings off stderr there too
    logging.getLogger("robustloc").setLevel(log_level)


@contextlib.contextmanager
def project_log_level(level: int):
    """Within the block, the project's log (logger ``robustloc``) passes only records at
    ``level`` or above, in this process and in the workers :func:`run_specs` starts."""
    logger = logging.getLogger("robustloc")
    old = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(old)


def run_all(config: CompareConfig, progress: bool = False) -> list[RunResult]:
    """Run every task of ``config`` (in ``config.jobs`` processes) and return results in merge order."""
    return run_specs(config.specs(), config.jobs, progress)


def run_specs(specs: list[RunSpec], jobs: int = 1, progress: bool = False) -> list[RunResult]:
    """Run ``specs`` (in ``jobs`` processes) and return their results in the order given."""
    bar = _progress(len(specs), progress)
    results: list[RunResult] = []
    try:
        if jobs == 1:
            for spec in specs:
                results.append(simulate_run(spec))
                bar.update(1)
        else:
            ctx = multiprocessing.get_context("spawn")
            chunk = max(1, min(8, len(specs) // (8 * jobs)))
            level = logging.getLogger("robustloc").getEffectiveLevel()
            with ctx.Pool(jobs, initializer=_worker_init, initargs=(level,)) as pool:
                for res in pool.imap(simulate_run, specs, chunksize=chunk):
                    results.append(res)
                    bar.update(1)
    finally:
        bar.close()
    for line in gate_restart_lines(results) + exception_lines(results):
        log.warning("%s", line)
    return results


def exception_lines(results: list[RunResult]) -> list[str]:
    """One line per (scenario, strategy) some of whose runs' estimator or planner raised an
    error (:attr:`RunResult.crash`): how many runs, and the first of them. Such a run is
    kept, counted and marked divergent (summary.json ``estimator_exceptions``), the other
    runs go on; this line keeps a real bug visible on stderr."""
    runs: dict[tuple[str, str], list[RunResult]] = {}
    for res in results:
        runs.setdefault((res.spec.scenario.name, res.spec.strategy), []).append(res)
    out = []
    for (scenario, strategy), rs in runs.items():
        crashed = [r for r in rs if r.crash]
        if crashed:
            out.append(f"{scenario}, {strategy}: {len(crashed)} of {len(rs)} runs raised and drove on blind, "
                       f"e.g. run {crashed[0].spec.run}, {crashed[0].crash}")
    return out


def gate_restart_lines(results: list[RunResult]) -> list[str]:
    """One line per scenario some of whose runs' estimator restarted from its records because
    the gate refused most new bearings (:attr:`RunResult.gate_restarts`), naming its strategies
    with their counts (:func:`robustloc.sim.report.gate_restart_text`). What the estimator
    warns at each restart (a service's operator needs each) a comparison says once, in merge
    order; summary.json keeps each strategy's count."""
    runs: dict[str, dict[str, list[int]]] = {}
    for res in results:
        runs.setdefault(res.spec.scenario.name, {}).setdefault(res.spec.strategy, []).append(res.gate_restarts)
    lines = []
    for scenario, by_strategy in runs.items():
        text = gate_restart_text({s: (sum(n), sum(1 for k in n if k), len(n)) for s, n in by_strategy.items()})
        if text:
            lines.append(f"{scenario}: {text}")
    return lines


def _progress(total: int, enabled: bool):
    return tqdm(total=total, unit="run", desc="compare", disable=not enabled, leave=False, dynamic_ncols=True)


# ----------------------------------------------------------------------------------------------
# CSV
# ----------------------------------------------------------------------------------------------

def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.10g}"
    return str(v)


def csv_text(results: list[RunResult], table: str = "rows") -> str:
    """runs.csv content: header + one row per (strategy, run, step); with ``table="paths"``
    paths.csv's: one row per (strategy, run, step, vehicle). Deterministic."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS if table == "rows" else PATH_COLUMNS)
    for res in results:
        for row in getattr(res, table):
            w.writerow([_fmt(v) for v in row])
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# The output folder
# ----------------------------------------------------------------------------------------------

#: the files :func:`compare` writes into its folder (paths.csv with a fleet; figures unless --no-figures)
RUN_FILES = ("runs.csv", "paths.csv", "summary.json", "summary.md") + FIGURE_NAMES
#: the files :func:`compare_seeds` writes beside its ``seed-N`` folders
SEEDS_FILES = ("seeds.md", "seeds.json")
#: the files ``robustloc compare --grid`` writes beside its scenario folders (sim.grid)
GRID_FILES = ("grid.json", "grid.md", "grid.png")
#: every file name a comparison writes into an output folder
OUTPUT_FILES = RUN_FILES + SEEDS_FILES + GRID_FILES


def check_output_dir(path: str | Path) -> None:
    """ConfigError unless ``path`` is, or can be made, a writable folder whose output names
    (:data:`OUTPUT_FILES`) are free for files; nothing is created."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise ConfigError(f"output directory {path} exists and is not a directory")
        taken = [n for n in OUTPUT_FILES if (path / n).is_dir()]
        if taken:
            raise ConfigError(f"cannot write {path / taken[0]}: a directory of that name is in the way")
        if not os.access(path, os.W_OK | os.X_OK):
            raise ConfigError(f"output directory {path} is not writable")
        return
    parent = next(p for p in path.absolute().parents if p.exists())
    if not parent.is_dir():
        raise ConfigError(f"cannot create output directory {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot create output directory {path}: {parent} is not writable")


def _json_of(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def _is_summary(data) -> bool:
    """A comparison's summary.json (the keys :func:`robustloc.sim.report.summarise` writes)."""
    return isinstance(data, dict) and {"scenario", "strategies", "checkpoints"} <= set(data)


def previous_outputs(out: str | Path) -> list[Path]:
    """The files and folders an earlier comparison wrote into ``out``, deepest first: its
    :data:`OUTPUT_FILES` when ``out`` holds its summary.json, seeds.json or grid.json (the
    tool's own, by their keys) or a ``seed-N`` folder with its summary.json, and likewise
    inside those ``seed-N`` folders and the scenario folders a grid.json names. Nothing
    else: a user's own file of another name, or a folder the tool did not make, is not listed."""
    out = Path(out)
    if not out.is_dir():
        return []
    summary, seeds, grid = (_json_of(out / n) for n in ("summary.json", "seeds.json", "grid.json"))
    ours = _is_summary(summary) or (isinstance(seeds, list) and bool(seeds) and all(_is_summary(s) for s in seeds))
    subfolders = sorted(p for p in out.glob("seed-*") if p.name[5:].isdigit())
    if isinstance(grid, dict) and isinstance(grid.get("table"), dict) and "strategies" in grid:
        ours = True
        subfolders += [out / n for n in grid["table"]
                       if isinstance(n, str) and n not in ("", ".", "..") and Path(n).name == n]
    found: list[Path] = []
    for sub in subfolders:
        if sub.is_dir() and not sub.is_symlink() and _is_summary(_json_of(sub / "summary.json")):
            ours = True
            found += previous_outputs(sub) + [sub]
    if not ours:
        return []
    return found + [out / n for n in OUTPUT_FILES if (out / n).is_file() or (out / n).is_symlink()]


def clear_previous_outputs(out: str | Path, paths: list[Path] | None = None) -> list[Path]:
    """Remove :func:`previous_outputs` of ``out``, or ``paths`` (such a list taken before a
    run that rewrites some of them itself: :func:`stale_outputs`), a folder only once it is
    empty (a user's file in it stays, and so does the folder); the paths removed."""
    removed = []
    for p in previous_outputs(out) if paths is None else paths:
        if not (p.exists() or p.is_symlink()):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                if not any(p.iterdir()):
                    p.rmdir()
                    removed.append(p)
            else:
                p.unlink()
                removed.append(p)
        except OSError as exc:
            raise ConfigError(f"cannot remove {p}, an earlier comparison's output: {exc}") from exc
    if removed:
        log.info("removed %d files of an earlier comparison in %s", len(removed), out)
    return removed


def stale_outputs(out: str | Path, keep: tuple[str, ...] = ()) -> list[Path]:
    """:func:`previous_outputs` of ``out`` but the folders named ``keep`` and what is in
    them (a comparison of several runs rewrites those itself): taken before the runs,
    removed after them (:func:`clear_previous_outputs`), so an interrupted run leaves the
    earlier one whole."""
    kept = [Path(out) / k for k in keep]
    return [p for p in previous_outputs(out) if not any(p == k or k in p.parents for k in kept)]


def make_output_dir(out: str | Path, clear: bool = True) -> Path:
    """``out`` checked (:func:`check_output_dir`), emptied of an earlier comparison's outputs
    (:func:`clear_previous_outputs`; not with ``clear`` False) and created."""
    out = Path(out)
    check_output_dir(out)
    if clear:
        clear_previous_outputs(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output directory {out}: {exc}") from exc
    return out


# ----------------------------------------------------------------------------------------------
# The comparison
# ----------------------------------------------------------------------------------------------

def named_strategies(text: str | None) -> tuple[str, ...]:
    """Canonical strategy names of ``text`` ("a,b"; None or "all": every strategy of
    :data:`~robustloc.sim.strategies.STRATEGIES`; "all" among other names: those strategies
    and then the others, e.g. ``all,oracle-d``); an empty or blank ``text`` is a ConfigError
    (an empty list names nothing, it does not mean all), and so is a name ``all`` already holds."""
    if text is not None and not str(text).strip():
        raise ConfigError("--strategies is empty: name at least one strategy (or 'all', or leave --strategies out)")
    tokens = [] if text is None else [t.strip() for t in str(text).split(",") if t.strip()]
    alls = [t for t in tokens if t.lower() == "all"]
    try:
        if text is None or not alls:
            return parse_strategies(text)
        others = parse_strategies(",".join(t for t in tokens if t.lower() != "all")) if len(alls) < len(tokens) else ()
    except ConfigError as exc:
        raise ConfigError(f"{exc}; --strategies also takes all (the {len(STRATEGIES)} rules run by default) and "
                          f"the compare-only {', '.join(ORACLES)}") from None
    twice = [t for t in others if t in STRATEGIES] or alls[1:]
    if twice:
        raise ConfigError(f"strategy listed twice in {text!r}: 'all' already holds {twice[0]}")
    return STRATEGIES + others


def _baseline_name(text: str) -> str:
    """The one canonical strategy name ``text`` names (ConfigError for none, several or 'all')."""
    blank_or_all = str(text).strip().lower() in ("", "all")
    if blank_or_all or len(parse_strategies(text)) != 1:
        raise ConfigError(f"--baseline names one strategy, got {text!r}")
    return parse_strategies(text)[0]


def compare_config(scenario: str | Scenario = "paper-2016", *, runs: int = DEFAULT_RUNS, steps: int | None = None,
                   strategies: str | tuple[str, ...] | None = None, estimator: str = "graph", seed: int = 0,
                   jobs: int = 1, guard: bool = True, candidates: int = DEFAULT_CANDIDATES,
                   baseline: str | None = None, covariance_scale: str = "model") -> CompareConfig:
    """The :class:`CompareConfig` of :func:`compare`'s arguments (ConfigError for a bad one)."""
    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    names = strategies if isinstance(strategies, tuple) else named_strategies(strategies)
    return CompareConfig(scenario=scn, strategies=names, runs=runs, steps=scn.steps if steps is None else steps,
                         estimator=estimator, seed=seed, jobs=jobs, guard=guard, candidates=candidates,
                         baseline=None if baseline is None else _baseline_name(baseline),
                         covariance_scale=covariance_scale)


#: the arguments of :func:`compare` that :func:`compare_config` takes
_CONFIG_ARGS = ("runs", "steps", "strategies", "estimator", "jobs", "guard", "candidates", "baseline",
                "covariance_scale")


def compare(scenario: str | Scenario = "paper-2016", *, runs: int = DEFAULT_RUNS, steps: int | None = None,
            strategies: str | tuple[str, ...] | None = None, estimator: str = "graph", seed: int = 0,
            jobs: int = 1, out: str | Path = "out/compare", guard: bool = True, candidates: int = DEFAULT_CANDIDATES,
            progress: bool = False, figures: bool = True, command: str | None = None,
            baseline: str | None = None, covariance_scale: str = "model") -> CompareResult:
    """Run the comparison and write runs.csv, summary.json, summary.md and the figures to ``out``.

    ``scenario``: preset or estimator-grid case name, TOML path or Scenario; ``steps``:
    default the scenario's; ``strategies``: "a,b" or a tuple (default all); ``baseline``: the
    rule every strategy is paired against, one of the strategies (None: identification-d when
    it is among them, else no pairing). Bad arguments and an output folder that cannot be
    written raise ConfigError before any run; once the runs are done an earlier comparison's
    outputs in ``out`` are removed (:func:`clear_previous_outputs`), so the folder holds this
    run's files only, beside any file of the user's.
    """
    config = compare_config(scenario, runs=runs, steps=steps, strategies=strategies, estimator=estimator, seed=seed,
                            jobs=jobs, guard=guard, candidates=candidates, baseline=baseline,
                            covariance_scale=covariance_scale)
    scn = config.scenario
    out = Path(out)
    check_output_dir(out)
    t0 = time.perf_counter()
    results = run_all(config, progress=progress)
    wall = time.perf_counter() - t0
    make_output_dir(out)
    csv_path = out / "runs.csv"
    csv_path.write_text(csv_text(results), encoding="utf-8")
    if scn.n_vehicles > 1:
        (out / "paths.csv").write_text(csv_text(results, "paths"), encoding="utf-8")
    summary = summarise(config, results, wall)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    where = scenario if isinstance(scenario, (str, Path)) else scn.name
    cmd = command or (f"robustloc compare --scenario {where} --runs {runs} --steps {config.steps} --jobs {jobs} "
                      f"--estimator {estimator} --seed {seed}{'' if guard else ' --no-guard'}"
                      f"{'' if covariance_scale == 'model' else ' --covariance-scale ' + covariance_scale} --out {out}")
    (out / "summary.md").write_text(markdown(summary, cmd), encoding="utf-8")
    figs: tuple[Path, ...] = ()
    if figures:
        data = arrays(results, config.strategies, config.runs, config.steps)
        figs = write_figures(out, config, data, summary, cmd)
    return CompareResult(out, csv_path, summary, wall, figs)


def compare_seeds(scenario: str | Scenario = "paper-2016", *, seeds: tuple[int, ...] = (0, 1),
                  out: str | Path = "out/compare", command: str | None = None, **kwargs) -> list[CompareResult]:
    """:func:`compare` once per seed into ``out/seed-<n>``, then ``out/seeds.md`` and
    ``out/seeds.json`` side by side (the within-seed CIs and the spread across seeds)."""
    seeds = tuple(seeds)
    if not seeds:
        raise ConfigError("no seed given: --seeds takes comma-separated seeds or ranges (0,1,2 or 0-2)")
    if len(set(seeds)) != len(seeds):
        twice = next(s for s in seeds if seeds.count(s) > 1)
        raise ConfigError(f"seeds must be distinct, got seed {twice} twice in {','.join(map(str, seeds))}")
    out = Path(out)
    check_output_dir(out)
    for s in seeds:                       # every seed's arguments and folder checked before any run
        compare_config(scenario, seed=s, **{k: v for k, v in kwargs.items() if k in _CONFIG_ARGS})
        check_output_dir(out / f"seed-{s}")
    stale = stale_outputs(out, tuple(f"seed-{s}" for s in seeds))
    make_output_dir(out, clear=False)      # the earlier outputs stay until these runs are done
    results = [compare(scenario, seed=s, out=out / f"seed-{s}", **kwargs) for s in seeds]
    clear_previous_outputs(out, stale)
    summaries = [r.summary for r in results]
    cmd = command or f"robustloc compare --seeds {','.join(map(str, seeds))} --out {out}"
    (out / "seeds.md").write_text(seeds_markdown(summaries, cmd), encoding="utf-8")
    (out / "seeds.json").write_text(json.dumps(summaries, indent=2) + "\n", encoding="utf-8")
    return results


#: most seeds one ``--seeds`` takes: a whole comparison each (1 000 of the default one are days)
MAX_SEEDS = 1000


def _seed_list(text: str) -> tuple[int, ...]:
    """--seeds' seeds: comma-separated integers or inclusive ranges, "0,3" or "0-3" or "0-2,7";
    at most MAX_SEEDS of them (counted before a range is built)."""
    seeds: list[int] = []
    try:
        for t in (t.strip() for t in text.split(",")):
            if not t:
                continue
            first, dash, last = t.partition("-")
            if not dash or not first.strip():          # "5", or "-5" (a negative seed: refused below)
                seeds.append(int(t))
                continue
            a, b = int(first), int(last)
            if b < a:
                raise ConfigError(f"--seeds range {t!r} is empty: write the smaller seed first")
            if len(seeds) + (b - a + 1) > MAX_SEEDS:
                raise ConfigError(f"--seeds gives more than {MAX_SEEDS} seeds ({t!r}): one comparison runs per seed")
            seeds += range(a, b + 1)
    except ValueError:
        raise ConfigError(f"--seeds must be comma-separated integers or ranges (0,1,2 or 0-2), got {text!r}") from None
    if len(seeds) > MAX_SEEDS:
        raise ConfigError(f"--seeds gives {len(seeds)} seeds, more than {MAX_SEEDS}: one comparison runs per seed")
    return tuple(seeds)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------

def register(subparsers) -> None:
    p = subparsers.add_parser(
        "compare",
        description=("Monte Carlo comparison of the decision rules on one scenario (Massein et al. 2016, "
                     "§3.3, Fig. 1): every strategy drives the same simulated noise in run i, and each is "
                     "compared run by run with a baseline (paired error ratio with an order-statistic 95 % CI, "
                     "win rate, Wilcoxon signed-rank test with Holm's adjustment across strategies). "
                     "Writes runs.csv, summary.json, summary.md and the figures to --out."))
    p.add_argument("--scenario", default=None,
                   help=f"preset ({', '.join(PRESETS)}), a case of the estimator grid ({', '.join(RUNNABLE_CASES)}) "
                        "or a .toml file (default paper-2016; not with --grid, whose file lists the scenarios)")
    p.add_argument("--runs", type=int, default=None,
                   help=f"Monte Carlo runs per strategy (default {DEFAULT_RUNS}; with --grid the file's runs, else 40)")
    p.add_argument("--steps", type=int, default=None, help="steps per run (default: the scenario's, 120)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--out", default="out/compare",
                   help="output directory (default out/compare); an earlier comparison's files in it are replaced, "
                        "other files are left alone")
    p.add_argument("--strategies", default=None,
                   help=f"comma-separated subset of: {', '.join(STRATEGIES)} (default, or all: all of these), and the "
                        f"compare-only {', '.join(ORACLES)} (know the true source), e.g. all,oracle-d")
    p.add_argument("--estimator", default=None, help="graph (GTSAM iSAM2, default) or implicit (pseudo-linear)")
    p.add_argument("--seed", type=int, default=None, help="base seed (default 0; not with --seeds)")
    p.add_argument("--grid", default=None, metavar="FILE",
                   help="a grid file (TOML): strategies x scenarios in one run, OUT/<scenario>/ each and "
                        "OUT/grid.md, grid.json, grid.png; --runs, --steps, --strategies, --seed, --estimator, "
                        "--candidates, --baseline, --no-guard fill the keys the file leaves out (one the file "
                        "sets otherwise is an error); not with --scenario or --seeds")
    p.add_argument("--seeds", default=None,
                   help="comma-separated seeds or ranges (0,1,2 or 0-2): one comparison per seed in OUT/seed-N and "
                        "OUT/seeds.md side by side")
    p.add_argument("--candidates", type=int, default=None,
                   help=f"candidate headings per plan (default {DEFAULT_CANDIDATES}; at least 3, the planner's "
                        "minimum)")
    p.add_argument("--baseline", default=None,
                   help=f"rule every strategy is paired against, one of --strategies (default {REFERENCE}, the "
                        "paper's classical design, when among them; else no pairing)")
    p.add_argument("--no-guard", action="store_true",
                   help="turn the trap guard off: the greedy criteria as published (line-of-sight trap visible)")
    p.add_argument("--covariance-scale", default=None, choices=COVARIANCE_SCALES,
                   help="the estimator's published source covariance, which the NEES reads: model (default) or "
                        "residual (scaled by the bearings' variance factor when significantly above 1; "
                        "docs/configuration.md); no decision changes. Not with --grid")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar, no result line, and the project's log below ERROR kept off stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.seeds is not None and args.seed is not None:
        raise ConfigError("--seed and --seeds cannot be combined: --seeds N,M names every seed")
    with project_log_level(logging.ERROR) if args.quiet else contextlib.nullcontext():
        return _run(args)


#: a grid file's key -> the flag that may fill it (sim.grid.GRID_KEYS)
GRID_FLAGS = {"runs": "--runs", "steps": "--steps", "strategies": "--strategies", "seed": "--seed",
              "estimator": "--estimator", "candidates": "--candidates", "baseline": "--baseline", "guard": "--no-guard"}


def grid_overrides(args) -> dict:
    """The grid keys the command line sets (:data:`GRID_FLAGS`), as the grid file would write
    them; ConfigError for --scenario and --seeds, which a grid cannot take."""
    why = {"--scenario": "the grid file lists its scenarios",
           "--seeds": "a grid runs one seed (its seed key, or --seed)"}
    why["--covariance-scale"] = "a grid compares the model's covariance"
    for flag, value in (("--scenario", args.scenario), ("--seeds", args.seeds),
                        ("--covariance-scale", getattr(args, "covariance_scale", None))):
        if value is not None:
            raise ConfigError(f"{flag} cannot be combined with --grid: {why[flag]}")
    given = {"runs": args.runs, "steps": args.steps, "seed": args.seed, "estimator": args.estimator,
             "candidates": args.candidates, "baseline": args.baseline,
             "strategies": None if args.strategies is None else list(named_strategies(args.strategies)),
             "guard": False if args.no_guard else None}
    return {k: v for k, v in given.items() if v is not None}


def _command() -> str | None:
    return "robustloc compare " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["compare"] else None


def _run(args) -> int:
    if not kernel_loaded():
        print("warning: the planner's compiled kernel is not built (pip install -e . builds it): "
              "the same decisions, several times slower", file=sys.stderr)
    if args.grid is not None:
        from robustloc.sim.grid import compare_grid

        result, _ = compare_grid(args.grid, out=args.out, jobs=args.jobs, figures=not args.no_figures,
                                 progress=not args.quiet and sys.stderr.isatty(), command=_command(),
                                 overrides=grid_overrides(args))
        if not args.quiet:
            print(f"wrote {Path(args.out) / 'grid.md'} ({len(result['table'])} scenarios x "
                  f"{len(result['strategies'])} strategies)")
        return 0
    strategies = named_strategies(args.strategies)   # unknown name or none -> ConfigError before any work
    kwargs = {"runs": DEFAULT_RUNS if args.runs is None else args.runs, "steps": args.steps, "strategies": strategies,
              "estimator": "graph" if args.estimator is None else args.estimator, "jobs": args.jobs, "guard": not args.no_guard,
              "candidates": DEFAULT_CANDIDATES if args.candidates is None else args.candidates,
              "baseline": args.baseline, "progress": not args.quiet and sys.stderr.isatty(),
              "covariance_scale": args.covariance_scale or "model",
              "figures": not args.no_figures, "command": _command()}
    scenario = "paper-2016" if args.scenario is None else args.scenario
    if args.seeds is not None:
        results = compare_seeds(scenario, seeds=_seed_list(args.seeds), out=args.out, **kwargs)
        if not args.quiet:
            print(f"wrote {Path(args.out) / 'seeds.md'} ({len(results)} seeds)")
        return 0
    result = compare(scenario, seed=args.seed or 0, out=args.out, **kwargs)
    if not args.quiet:
        print(f"wrote {result.csv_path.parent} in {result.wall_seconds:.1f} s")
        c = result.summary["claims"].get("best_30_percent_lower")
        if c and c.get("best"):
            ci = (f"no 95 % CI with fewer than {MIN_CI_RUNS} runs" if result.summary["runs"] < MIN_CI_RUNS else
                  "95 % CI " + ", ".join("–" if v is None else f"{v:.3f}" for v in c["median_ratio_ci"]))
            why = (f" ({', '.join(c['passing'])})" if c.get("passing") and c["result"] == "holds" else
                   f" ({c['why']})" if c.get("why") else "")
            print(f"best uncertainty-aware rule: {c['best']}, paired median error ratio to {REFERENCE} "
                  f"{c['median_ratio']:.3f} [{ci}], {c['divergent_runs']} divergent; "
                  f"any rule at least 30 % lower (CI upper end <= 0.70, p (Holm) < 0.05, no divergent run): "
                  f"{c['result']}{why}")
    return 0


__all__ = ["GRID_FLAGS", "OUTPUT_FILES", "CompareConfig", "CompareResult", "check_output_dir", "clear_previous_outputs",
           "compare", "compare_config", "compare_seeds", "csv_text", "exception_lines", "gate_restart_lines", "grid_overrides",
           "make_output_dir",
           "stale_outputs",
           "previous_outputs", "project_log_level", "register", "run", "run_all", "run_specs"]
