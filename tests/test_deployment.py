"""The deployment kit: the sample service.toml is `serve --print-config` and loads back,
the systemd unit verifies, `serve` speaks sd_notify (a long restore asks for more start-up
time as it goes), a built wheel ships every example, and one distribution provides cv2."""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import pytest
from conftest import free_port

import robustloc
from robustloc.cli import main
from robustloc.service.config import ServiceConfig, load_config, setting_names
from robustloc.service.daemon import zenoh_settings
from robustloc.service.journal import Journal, open_existing

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from step import Rover  # the in-process rover of benchmarks/step.py

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "service" / "examples"
SAMPLE = EXAMPLES / "service.toml"
UNIT = EXAMPLES / "robustloc.service"


def test_sample_config_is_print_config_of_the_defaults_and_loads_back(capsys, tmp_path, monkeypatch):
    assert main(["serve", "--print-config"]) == 0
    printed = capsys.readouterr().out
    assert printed == SAMPLE.read_text(), "service/examples/service.toml is stale: robustloc serve --print-config"
    loaded = load_config(SAMPLE)
    assert loaded == ServiceConfig() and loaded.warnings == ()
    for name in setting_names():
        key = {"zenoh_config": "config_file"}.get(name, name.removeprefix("zenoh_"))
        assert f"\n{key} = " in printed, key
    # the effective config, flags over file, round-trips too
    conf = tmp_path / "mine.toml"
    conf.write_text('[service]\ncriterion = "lookahead-d"\n[zenoh]\nconfig_file = "z.json5"\n')
    assert main(["serve", "--config", str(conf), "--print-config", "--vehicle", "3", "--vehicle", "4",
                 "--zenoh-listen", "tcp/127.0.0.1:7447", "--zenoh-multicast-scouting"]) == 0
    (tmp_path / "printed.toml").write_text(capsys.readouterr().out)
    again = load_config(tmp_path / "printed.toml")
    assert again == ServiceConfig(criterion="lookahead-d", vehicles=(3, 4), zenoh_listen=("tcp/127.0.0.1:7447",),
                                  zenoh_config="z.json5", zenoh_multicast_scouting=True)
    # and the service opens its session with what the flags said, $ZENOH_CONFIG aside
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    assert zenoh_settings(again).multicast_scouting and zenoh_settings(again).config_file == "z.json5"
    monkeypatch.setenv("ZENOH_CONFIG", "/etc/z.json5")
    assert zenoh_settings(ServiceConfig()).config_file == "/etc/z.json5"
    # --foxglove makes plan_candidates 0 into the view's fan for the run, and --print-config says so
    assert main(["serve", "--print-config", "--foxglove", "0"]) == 0
    assert "\nplan_candidates = 72\n" in capsys.readouterr().out
    conf.write_text("[service]\nplan_candidates = 10\n")
    assert main(["serve", "--config", str(conf), "--print-config", "--foxglove", "0"]) == 0
    assert "\nplan_candidates = 10\n" in capsys.readouterr().out


def test_configuration_md_lists_every_setting_with_its_default():
    """docs/configuration.md's table of service.toml keys is the one a user reads: each setting
    is a row, under its TOML name, with the default --print-config writes."""
    printed = tomllib.loads(SAMPLE.read_text())
    text = (ROOT / "docs" / "configuration.md").read_text()
    table = text[text.index("| key | default | meaning |"):].split("\n\n", 1)[0]
    rows = {}
    for line in table.splitlines()[2:]:
        names, defaults = (cell.strip() for cell in line.split(" | ")[:2])
        section = "zenoh." if names.startswith("| `[zenoh] ") else ""
        names = names.removeprefix("| ").replace("[zenoh] ", "").split(" / ")
        defaults = defaults.split(" / ")   # one for all the row's names, or one each
        for i, name in enumerate(names):
            default = defaults[min(i, len(defaults) - 1)].strip("`")
            rows[section + name.strip("`")] = tomllib.loads(f"v = {default}")["v"]
    expected = {**printed["service"], **{f"zenoh.{k}": v for k, v in printed["zenoh"].items()}}
    assert len(expected) == len(setting_names())
    assert rows == expected


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_unit_verifies(tmp_path):
    text = UNIT.read_text()
    assert "Type=notify" in text and "Restart=on-failure" in text and "WatchdogSec=" in text
    # verify checks that ExecStart exists: point it at this environment's robustloc
    unit = tmp_path / "robustloc.service"
    unit.write_text(text.replace("/opt/robustloc/.venv/bin/robustloc", str(Path(sys.executable).parent / "robustloc")))
    done = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60,
                          check=False)
    assert done.returncode == 0 and not done.stderr.strip() and not done.stdout.strip(), done.stderr


def test_serve_tells_systemd_ready_watchdog_and_stopping(tmp_path):
    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(60)
        env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="400000", PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-m", "robustloc", "serve", "--journal", str(tmp_path / "j.db"),
                                 "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            first = sock.recv(4096).decode()
            assert first.startswith("READY=1\n") and "STATUS=serving vehicles [1]" in first
            assert sock.recv(4096) == b"WATCHDOG=1"
            assert sock.recv(4096) == b"WATCHDOG=1"
            proc.send_signal(signal.SIGTERM)
            while (msg := sock.recv(4096)) == b"WATCHDOG=1":
                pass
            assert msg == b"STOPPING=1"
            assert proc.wait(timeout=30) == 0, proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()


#: `robustloc -v serve ...` with the restore's report and log intervals made short (the
#: journal of a test restores in seconds, a mission's in minutes)
SHORT_REPORTS = ("import sys; from robustloc.service import recovery; recovery.RESTORE_REPORT_INTERVAL = {0}; "
                 "recovery.RESTORE_LOG_INTERVAL = {0}; from robustloc.cli import main; sys.exit(main(sys.argv[1:]))")


def test_a_long_restore_extends_the_start_timeout_as_it_goes_until_ready(tmp_path):
    from robustloc.service.cli import RESTORE_EXTEND

    interval, steps = 0.3, 800
    with Journal(tmp_path / "j.db") as journal:   # a mission of 800 steps, as the service journaled it
        rover = Rover(journal, "posterior-d", ServiceConfig().lag)
        for _ in range(steps):
            rover.step()
    with open_existing(tmp_path / "j.db") as reader:
        total = reader.count()
    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(120)
        env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="400000", PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-c", SHORT_REPORTS.format(interval), "-v", "serve", "--journal",
                                 str(tmp_path / "j.db"), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
                                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            extends = []   # (monotonic s received, s granted, events done)
            while not (msg := sock.recv(4096).decode()).startswith("READY=1"):
                received = time.monotonic()
                head, status = msg.split("\n")   # nothing else (no WATCHDOG=1) before READY=1
                assert head.startswith("EXTEND_TIMEOUT_USEC=") and status.startswith("STATUS=restoring the journal: ")
                done, of, n, events = status.removeprefix("STATUS=restoring the journal: ").split(" ")
                assert (of, int(n), events) == ("of", total, "events"), status
                extends.append((received, int(head.removeprefix("EXTEND_TIMEOUT_USEC=")) / 1e6, int(done)))
            ready = time.monotonic()
            assert "STATUS=serving vehicles [1]" in msg
            assert len(extends) >= 3, extends   # the start, the replay's own reports, its end
            assert all(granted == pytest.approx(RESTORE_EXTEND * interval, abs=1e-6) for _t, granted, _d in extends)
            done = [d for _t, _g, d in extends]
            assert done[0] == 0 and done[-1] == total and done == sorted(done) and len(set(done)) > 2, done
            # each report came before the time the one before granted ran out, and READY=1 too
            arrived = [t for t, _g, _d in extends] + [ready]
            for (t, granted, _d), after in zip(extends, arrived[1:]):
                assert after < t + granted, (after - t, granted)
            assert sock.recv(4096) == b"WATCHDOG=1"   # the watchdog's pings only once ready
            proc.send_signal(signal.SIGTERM)
            while (msg := sock.recv(4096).decode()) == "WATCHDOG=1":
                pass
            assert msg == "STOPPING=1"
            assert proc.wait(timeout=60) == 0
            err = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    # and the same progress on stderr and in the log, for whoever runs it without systemd
    printed = [line for line in err.splitlines() if line.startswith("robustloc serve: restoring the journal: ")]
    assert printed and all(line.endswith(f" of {total} events") for line in printed), err[-2000:]
    lines = [line for line in err.splitlines() if "restoring the journal" in line and line not in printed]
    assert lines and all(f" of {total} events, " in line for line in lines), err[-2000:]
    assert f"restored from journal {tmp_path / 'j.db'}: {total} events" in err


@pytest.mark.slow
def test_a_built_wheel_ships_every_example_and_the_module_entry(tmp_path):
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("robustloc", "graphs", "service", "bridges", "sim"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"),
                           str(src)], capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    # one version source: robustloc.__version__
    (wheel,) = (tmp_path / "dist").glob(f"robustloc-{robustloc.__version__}-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    examples = sorted(p.name for p in EXAMPLES.iterdir())
    assert {"zenoh-acl.json5", "zenoh-tls-peer.json5", "service.toml", "robustloc.service"} <= set(examples)
    missing = [e for e in examples if f"robustloc/service/examples/{e}" not in names]
    assert not missing, missing
    assert "robustloc/__main__.py" in names


def test_one_distribution_provides_cv2():
    owners = sorted({d.metadata["Name"] for d in importlib.metadata.distributions()
                     if any(str(f) == "cv2/__init__.py" for f in (d.files or ()))})
    assert owners == ["opencv-python-headless"], owners
    import cv2
    assert cv2.imread is not None


def test_the_documented_start_line_is_the_one_serve_prints():
    """docs/deployment.md's example: the defaults' start line, listening on 7447."""
    from robustloc.bridges.zenoh_session import ZenohSettings, describe
    from robustloc.service.cli import start_line

    line = start_line(ServiceConfig(), describe(ZenohSettings(listen=("tcp/127.0.0.1:7447",))))
    assert f"\n{line}\n" in (ROOT / "docs" / "deployment.md").read_text()
