"""The daemon installs without the extras: with OpenCV, matplotlib, tqdm, mcap and
foxglove-sdk unimportable, every command is still listed, the service's commands run,
and a command that needs an extra says which in one line (exit 1) and writes nothing."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXTRA_MODULES = ("cv2", "matplotlib", "tqdm", "mcap", "foxglove")
# a process where the extras' modules do not exist (as after `pip install robustloc`): it
# runs each command line of argv (JSON) and prints [exit code, stdout, stderr] of each
LEAN = f"""
import contextlib, importlib.abc, io, json, sys
class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in json.loads(sys.argv[2]):
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, NotInstalled())
from robustloc.cli import main
results = []
for args in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(args)
        except SystemExit as exc:
            code = exc.code
    results.append([code, out.getvalue(), err.getvalue()])
print(json.dumps(results))
"""


def lean(*commands: list[str], cwd: Path, missing: tuple[str, ...] = EXTRA_MODULES) -> list[tuple[int, str, str]]:
    done = subprocess.run([sys.executable, "-c", LEAN, json.dumps(commands), json.dumps(missing)],
                          capture_output=True, text=True,
                          timeout=120, cwd=cwd, check=False)
    assert done.returncode == 0, done.stderr
    return [tuple(r) for r in json.loads(done.stdout.splitlines()[-1])]


def test_base_dependencies_are_the_daemons_and_the_extras_hold_the_rest():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = " ".join(project["dependencies"])
    extras = project["optional-dependencies"]
    for dist in ("opencv", "matplotlib", "tqdm", "mcap", "foxglove"):
        assert dist not in base, dist
    assert any("opencv-python-headless" in d for d in extras["vision"])
    assert "robustloc[vision]" in extras["demo"] and any("matplotlib" in d for d in extras["demo"])
    assert extras["all"] == ["robustloc[demo,export,foxglove]"] and "robustloc[all]" in extras["test"]


def test_without_the_extras_the_service_runs_and_the_rest_says_what_to_install(tmp_path):
    refused = {("demo", "--steps", "3", "--out", "out"): "demo", ("sim", "--camera", "--vehicle", "2"): "vision",
               ("compare", "--runs", "2", "--out", "out"): "demo", ("bridge", "vision", "--vehicle", "1"): "vision",
               ("serve", "--journal", "j.db", "--foxglove", "0"): "foxglove"}
    (code, helped, _), (pcode, printed, perr), *rest = lean(["--help"], ["serve", "--print-config"],
                                                           *map(list, refused), cwd=tmp_path)
    assert code == 0
    for cmd in ("demo", "serve", "router", "view", "replay", "sim", "compare", "bridge", "client", "export",
                "schemas"):
        assert f"    {cmd} " in helped, cmd
    assert pcode == 0 and "criterion" in printed, perr
    for (args, extra), (code, _out, err) in zip(refused.items(), rest):
        assert code == 1 and err.count("\n") == 1, (args, err)
        assert f"pip install 'robustloc[{extra}]'" in err, (args, err)
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())   # nothing written by a refusal


@pytest.mark.parametrize("missing", [EXTRA_MODULES, ("cv2",), ("tqdm",), ("matplotlib",)])
def test_robustloc_help_lists_as_not_installed_exactly_the_commands_that_say_so(tmp_path, missing):
    """--help imports no command's module (docs/performance.md): the extras' modules each
    command's import needs are the dispatcher's to say, and they must match what it imports."""
    from robustloc.cli import COMMAND_MODULES
    commands = [c for source in COMMAND_MODULES for c in source.lines]
    (_, helped, _), *ran = lean(["--help"], *[[c, "--help"] for c in commands], cwd=tmp_path, missing=missing)
    listed = {line.split()[0] for line in helped.splitlines() if "(not installed: " in line}
    refused = {c for c, (code, _out, err) in zip(commands, ran) if code == 1 and "pip install" in err}
    assert listed == refused, (missing, listed, refused)


def test_a_comparison_runs_without_opencv(tmp_path):
    """A comparison never uses a camera: without OpenCV (the vision extra) it runs and writes
    its files; only the camera's commands (sim --camera, bridge vision) say to install it."""
    (code, out, err), = lean(["compare", "--runs", "2", "--steps", "3", "--strategies", "identification-d,straight",
                              "--no-figures", "--quiet", "--out", "out"], cwd=tmp_path, missing=("cv2",))
    assert code == 0, err
    assert {"runs.csv", "summary.json", "summary.md"} <= {p.name for p in (tmp_path / "out").iterdir()}
