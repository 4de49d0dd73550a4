"""A command imports what it needs, not what every command needs (docs/performance.md).

Each case runs ``robustloc`` in a fresh process and lists the modules it imported
(``sys.modules`` at exit): a regression that makes ``--help`` or the client load GTSAM,
matplotlib or OpenCV again fails here, whatever the machine's load.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# runs robustloc's main with argv (JSON) and prints its exit code and the modules it imported
PROBE = """
import json, sys
from robustloc.cli import main
try:
    code = main(json.loads(sys.argv[1]))
except SystemExit as exc:
    code = exc.code
print(json.dumps([code, sorted(sys.modules)]), file=sys.stderr)
"""
HEAVY = ("gtsam", "matplotlib", "cv2", "scipy", "pymavlink", "zenoh", "numpy", "tqdm")


def imported(*argv: str) -> tuple[int, set[str]]:
    done = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv)], capture_output=True, text=True,
                          timeout=120, check=False)
    code, modules = json.loads(done.stderr.strip().splitlines()[-1])
    return code, {m.split(".")[0] for m in modules}


@pytest.mark.parametrize("argv, allowed", [
    (["--help"], ()),
    (["--version"], ()),
    (["nosuch"], ()),
    (["client", "--help"], ("zenoh",)),
    (["client", "--zenoh-connect", "tcp/127.0.0.1:9", "watch", "--wait", "-1"], ("zenoh",)),
])
def test_a_command_imports_none_of_the_heavy_modules_it_does_not_use(argv, allowed):
    code, top = imported(*argv)
    assert code in (0, 1), code
    assert "robustloc" in top
    assert sorted(top & set(HEAVY)) == sorted(allowed), argv


def test_the_service_still_loads_its_dependencies_before_it_runs():
    """serve's module (the daemon, GTSAM, MAVLink) is imported when its command line is
    parsed, so a missing dependency fails before anything is done; OpenCV and matplotlib,
    which it does not use, are not."""
    code, top = imported("serve", "--print-config")
    assert code == 0
    assert {"gtsam", "numpy", "pymavlink", "zenoh"} <= top
    assert not top & {"cv2", "matplotlib", "tqdm"}


def test_a_comparison_loads_no_opencv():
    """``robustloc compare`` loads what its runs use (GTSAM, numpy, tqdm) when its command line
    is parsed, and not OpenCV: no comparison uses a camera (sim.sensors imports the frame
    codec only when a CameraSensor is made)."""
    code, top = imported("compare", "--help")
    assert code == 0
    assert {"gtsam", "numpy", "tqdm"} <= top
    assert not top & {"cv2", "matplotlib"}
