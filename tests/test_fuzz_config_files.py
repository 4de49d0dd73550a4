"""Config files given to ``robustloc serve``: wrong types, missing
file, bad TOML, unusable journal path -> one clear line on stderr, exit 1, nothing written;
unknown sections and keys -> the same, and with ``--allow-unknown`` a warning and the service runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from conftest import free_port

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def serve(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robustloc.cli", "serve", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV)


@pytest.mark.parametrize("case", ["missing", "wrong-type", "bad-toml", "journal-is-dir", "journal-dir-missing",
                                  "wrong-list", "bad-criterion", "unknown-key", "unknown-section", "unknown-zenoh-key"])
def test_bad_config_file_one_line_exit_1_nothing_written(tmp_path, case):
    cfg = tmp_path / "service.toml"
    journal = tmp_path / "j.db"
    body = {
        "wrong-type": f'[service]\njournal = "{journal}"\ncandidates = "many"\n',
        "bad-toml": "[service\njournal = 1\n",
        "journal-is-dir": f'[service]\njournal = "{tmp_path}"\n',
        "journal-dir-missing": f'[service]\njournal = "{tmp_path / "no" / "dir" / "j.db"}"\n',
        "wrong-list": f'[service]\njournal = "{journal}"\nvehicles = 3\n',
        "bad-criterion": f'[service]\njournal = "{journal}"\ncriterion = "best"\n',
        "unknown-key": f'[service]\njournal = "{journal}"\ncandiates = 90\n',
        "unknown-section": f'[service]\njournal = "{journal}"\n[servce]\ncandidates = 90\n',
        "unknown-zenoh-key": f'[service]\njournal = "{journal}"\n[zenoh]\nlisten_on = ["tcp/127.0.0.1:7447"]\n',
    }.get(case)
    if body is not None:
        cfg.write_text(body)
    before = sorted(p.name for p in tmp_path.iterdir())
    r = serve("--config", str(cfg), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 1, (case, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, (case, r.stderr)
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == before, case   # nothing written
    assert not (tmp_path / "no").exists()


def test_allow_unknown_warns_and_the_service_runs(tmp_path):
    cfg = tmp_path / "service.toml"
    cfg.write_text(f'[service]\njournal = "{tmp_path / "j.db"}"\nfrobnicate = 1\n[zenoh]\nturbo = true\n'
                   f'[extra]\nx = 1\n')
    proc = subprocess.Popen([sys.executable, "-m", "robustloc.cli", "serve", "--allow-unknown", "--config", str(cfg),
                             "--zenoh-listen",
                             f"tcp/127.0.0.1:{free_port()}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV)
    try:
        assert "robustloc serve" in proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    for key in ("frobnicate", "turbo", "extra"):
        assert key in err
    assert (tmp_path / "j.db").exists()
