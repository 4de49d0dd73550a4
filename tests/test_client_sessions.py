"""The sessions a user opens from the docs listen only where they are told: the example
bearing publisher (a process) and the client snippets of README.md, docs/api.md and
docs/ardupilot.md open no listener of their own (zenoh's peer default is every interface)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from conftest import listening_ports, open_zenoh_pair, wait_until

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "bearing_publisher.py"
DOCS = (ROOT / "README.md", ROOT / "docs" / "api.md", ROOT / "docs" / "ardupilot.md")


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.DOTALL)


def test_the_example_publisher_listens_nowhere():
    pair = open_zenoh_pair()
    port = int(pair.endpoint.rsplit(":", 1)[1])
    assert port in listening_ports(os.getpid())   # the probe sees a listener where there is one
    sensor = subprocess.Popen([sys.executable, str(EXAMPLE), "--connect", pair.endpoint, "--vehicle", "1",
                               "--beacon", "100,40"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        # connected: the service side's session has a second peer (b, and the example)
        assert wait_until(lambda: len(list(pair.a.info.peers_zid())) >= 2 or sensor.poll() is not None, 60), \
            "the example did not connect"
        assert sensor.poll() is None, sensor.stderr.read().decode()
        assert listening_ports(sensor.pid) == set()
        # SIGTERM (a supervisor, the tests' own teardown) and Ctrl-C stop it cleanly, whichever
        # thread takes the signal: its session closed, exit 0, no traceback
        sensor.terminate()
        assert sensor.wait(timeout=20) == 0, sensor.stderr.read().decode()
        assert b"Traceback" not in sensor.stderr.read()
    finally:
        if sensor.poll() is None:
            sensor.kill()
            sensor.wait(timeout=20)
        pair.b.close()
        pair.a.close()


def test_the_api_doc_client_session_listens_nowhere():
    """docs/api.md's zenoh-python ``session()``, run as written."""
    block = next(b for b in python_blocks(ROOT / "docs" / "api.md") if "def session(" in b)
    source = block[:block.index("return zenoh.open(conf)") + len("return zenoh.open(conf)")]
    namespace: dict = {}
    exec(compile(source, "docs/api.md", "exec"), namespace)
    pair = open_zenoh_pair()
    before = listening_ports(os.getpid())
    try:
        with namespace["session"](pair.endpoint) as s:
            assert wait_until(lambda: list(s.info.peers_zid()), 30)
            assert listening_ports(os.getpid()) == before
    finally:
        pair.b.close()
        pair.a.close()


def test_every_doc_snippet_session_sets_where_it_listens():
    """A snippet that builds a zenoh config sets ``listen/endpoints``; the others open
    robustloc's own session (open_session: no listener unless given one)."""
    opened = 0
    for path in DOCS:
        for block in python_blocks(path):
            if "zenoh.open(" in block or "open_session(" in block:
                opened += 1
                assert "open_session(" in block or '"listen/endpoints"' in block, (path.name, block[:200])
    assert opened >= 3
