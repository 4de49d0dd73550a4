"""The daemon installs without the extras: with OpenCV, matplotlib, tqdm, mcap and
foxglove-sdk unimportable, every command is still listed, the service's commands run,
and a command that needs an extra says which in one line (exit 1) and writes nothing."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXTRA_MODULES = ("cv2", "matplotlib", "tqdm", "mcap", "foxglove")
# a process where the extras' modules do not exist (as after `pip install robustloc`)
LEAN = f"""
import importlib.abc, sys
class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {EXTRA_MODULES!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, NotInstalled())
from robustloc.cli import main
sys.exit(main(sys.argv[1:]))
"""


def lean(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LEAN, *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, check=False)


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
    helped = lean("--help", cwd=tmp_path)
    assert helped.returncode == 0, helped.stderr
    for cmd in ("demo", "serve", "router", "view", "replay", "sim", "compare", "bridge", "client", "export",
                "schemas"):
        assert f"    {cmd} " in helped.stdout, cmd
    printed = lean("serve", "--print-config", cwd=tmp_path)
    assert printed.returncode == 0 and "criterion" in printed.stdout, printed.stderr
    for args, extra in ((("demo", "--steps", "3", "--out", "out"), "demo"), (("sim", "--vehicle", "2"), "demo"),
                        (("bridge", "vision", "--vehicle", "1"), "vision"),
                        (("serve", "--journal", "j.db", "--foxglove", "0"), "foxglove")):
        done = lean(*args, cwd=tmp_path)
        assert done.returncode == 1 and done.stderr.count("\n") == 1, (args, done.stderr)
        assert f"pip install 'robustloc[{extra}]'" in done.stderr, (args, done.stderr)
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())   # nothing written by a refusal
