"""A benchmark's command line refuses what it cannot measure in one line, before any work."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.parametrize("args", [["--steps", "30"], ["--runs", "0"]])
def test_fig1b_refuses_a_run_without_its_checkpoints(args):
    # the figure's checkpoints are steps 40, 80 and the last: fewer steps have no 80th step to show
    p = subprocess.run([sys.executable, str(BENCHMARKS / "fig1b.py"), *args], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("fig1b.py: error: --steps must be at least 80") and "Traceback" not in p.stderr


@pytest.mark.parametrize("args, said", [(["--inbox", "--frames", "0"], "--frames must be at least 1"),
                                        (["--inbox", "--inbox-bytes", "-5"], "--inbox-bytes must be 0 (no bound) or more"),
                                        (["--every", "0"], "--steps and --every must be at least 1"),
                                        (["--steps", "5"], "--from must be a step of the run, 1..5")])
def test_memory_refuses_what_it_cannot_measure_before_opening_anything(args, said):
    # --inbox --frames 0 was an IndexError after two Zenoh sessions opened, --inbox-bytes -5 the link's InputError
    p = subprocess.run([sys.executable, str(BENCHMARKS / "memory.py"), *args], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines()[-1].startswith(f"memory.py: error: {said}") and "Traceback" not in p.stderr


#: prints each script's exit code and ``--help`` output, every script run as ``python SCRIPT --help``
#: runs it (``__main__``, its folder first on sys.path) but in one interpreter: one import of
#: GTSAM, numpy and pymavlink for all of them, not one each
HELP_EACH = """
import contextlib, io, json, runpy, sys
scripts = sys.argv[1:]
out = {}
for script in scripts:
    sys.argv = [script, "--help"]
    sys.path.insert(0, script.rsplit("/", 1)[0])
    text = io.StringIO()
    code = 0
    with contextlib.redirect_stdout(text):
        try:
            runpy.run_path(script, run_name="__main__")
        except SystemExit as exc:
            code = exc.code
    sys.path.pop(0)
    out[script] = [code, text.getvalue()]
print(json.dumps(out))
"""


def test_make_bench_runs_every_benchmark_that_needs_no_input():
    # `make bench` runs each listed script with its defaults: none may require an argument
    root = BENCHMARKS.parent
    recipe = subprocess.run(["make", "-n", "-C", str(root), "bench"], capture_output=True, text=True, timeout=60).stdout
    loop = next(line for line in recipe.splitlines() if line.startswith("for b in benchmarks/"))
    listed = set(loop.split(" in ", 1)[1].split(";", 1)[0].split())
    every = {f"benchmarks/{p.name}" for p in BENCHMARKS.glob("*.py")}
    assert listed == every - {"benchmarks/no_guard.py"}
    scripts = [str(root / script) for script in sorted(listed)]
    run = subprocess.run([sys.executable, "-c", HELP_EACH, *scripts], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    usages = json.loads(run.stdout)
    assert sorted(usages) == scripts
    # the same text as the script's own process prints
    alone = subprocess.run([sys.executable, scripts[0], "--help"], capture_output=True, text=True, timeout=120)
    assert alone.returncode == 0 and usages[scripts[0]] == [0, alone.stdout]
    for script, (code, usage) in usages.items():
        assert code == 0, f"{script} --help exited {code}"
        head = usage.split("\n\n", 1)[0].replace("\n", " ")
        words = [w for w in head.split()[2:] if not w.startswith("[") and not w.endswith("]")
                 and not w.isupper() and not w.startswith("{")]
        assert words == [], f"{script} needs {words}"
    needs = subprocess.run([sys.executable, str(BENCHMARKS / "no_guard.py")], capture_output=True, text=True, timeout=60)
    assert needs.returncode == 2 and "dirs" in needs.stderr


@pytest.mark.parametrize(("args", "says"), [(["--runs", "0"], "--runs must be at least 1"),
                                            (["--sizes", "20,x"], "--sizes must be integers"),
                                            (["--sizes", "1"], "--sizes must be bearing counts")])
def test_source_solve_refuses_what_it_cannot_time(args, says):
    p = subprocess.run([sys.executable, str(BENCHMARKS / "source_solve.py"), *args], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines()[-1].startswith(f"source_solve.py: error: {says}") and "Traceback" not in p.stderr


BEHIND2 = """
name = "behind2"
source = [-3.0, -2.0]
start = [0.0, 0.0]
start_heading_deg = 123.0
step = 0.05
bearing_bound_deg = 5.0
bearing_noise = "gaussian"
steps = 60
"""


def test_no_guard_reads_the_step_of_a_scenario_file_from_summary_json(tmp_path):
    from robustloc.sim.compare import compare

    (tmp_path / "behind2.toml").write_text(BEHIND2)
    compare(str(tmp_path / "behind2.toml"), runs=2, steps=9, strategies="identification-d,posterior-d",
            figures=False, out=tmp_path / "on")
    compare(str(tmp_path / "behind2.toml"), runs=2, steps=9, strategies="identification-d,posterior-d",
            figures=False, guard=False, out=tmp_path / "off")
    p = subprocess.run([sys.executable, str(BENCHMARKS / "no_guard.py"), str(tmp_path / "on"), str(tmp_path / "off")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rows = [line.split(" | ")[0].lstrip("| ") for line in p.stdout.splitlines()[2:]]
    assert rows == ["identification-d", "posterior-d", "posterior-d (no guard)"]
    compare("paper-2016", runs=2, steps=9, strategies="identification-d", figures=False, out=tmp_path / "paper")
    p = subprocess.run([sys.executable, str(BENCHMARKS / "no_guard.py"), str(tmp_path / "on"), str(tmp_path / "paper")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "do not pair" in p.stderr and "Traceback" not in p.stderr


def test_horizon_benchmark_runs_each_horizon_it_labels():
    # each line is its own horizon's runs, whatever the order: the rows differ between
    # horizons and a row does not depend on where it is listed
    def rows(horizons):
        p = subprocess.run([sys.executable, str(BENCHMARKS / "horizon.py"), "--runs", "2", "--steps", "40",
                            "--horizons", horizons], capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr
        return {r["horizon"]: r for r in map(json.loads, p.stdout.splitlines())}
    a, b = rows("20,60"), rows("60,20")
    assert sorted(a) == [20, 60] and a == b
    assert (a[20]["median_ratio"], a[20]["final_distance"]) != (a[60]["median_ratio"], a[60]["final_distance"])


@pytest.mark.parametrize("args", [["--rule", "posterior-d", "--horizons", "20"], ["--horizons", "20,x"],
                                  ["--horizons", "0"]])
def test_horizon_benchmark_refuses_a_horizon_its_rule_cannot_take(args):
    p = subprocess.run([sys.executable, str(BENCHMARKS / "horizon.py"), *args], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stdout == "" and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith("horizon.py: error: --rule")


#: a fleet whose second vehicle starts 4 m off a source 1 m from the first: the comparison's
#: initial range is their mean (2.5 m: "divergent" above 1.25 m), vehicle 1's distance 1 m
TWO_RANGES = """\
name = "two-ranges"
source = [0.0, 1.0]
vehicles = [{start = [0.0, 5.0]}]
"""


def test_no_guard_counts_divergent_runs_as_the_comparison_does(tmp_path):
    from robustloc.sim.compare import compare

    (tmp_path / "two.toml").write_text(TWO_RANGES)
    compare(str(tmp_path / "two.toml"), runs=6, steps=4, strategies="identification-d,straight", figures=False,
            out=tmp_path / "out")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    p = subprocess.run([sys.executable, str(BENCHMARKS / "no_guard.py"), str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    counted = {cells[0]: int(cells[3].split("/")[0]) for cells in
               (line.strip("| ").split(" | ") for line in p.stdout.splitlines()[2:])}
    assert counted == {s: e["divergent_runs"] for s, e in summary["strategies"].items()}
