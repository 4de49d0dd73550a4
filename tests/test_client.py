"""``robustloc client`` against a running service over real Zenoh: status, estimate, watch,
config get/set, mission commands; refusals and silence are one line and exit 1."""

from __future__ import annotations

import json
import signal
import threading

import pytest
from conftest import free_port, wait_until
from test_service import Mission

from robustloc.bridges.messages import Estimate
from robustloc.cli import main
from robustloc import client as client_module
from robustloc.client import parse_changes
from robustloc.errors import ConfigError
from robustloc.service.daemon import Service


def client(capsys, endpoint: str, *args: str) -> tuple[int, list, str]:
    code = main(["client", "--zenoh-connect", endpoint, "--timeout", "10", *args])
    out, err = capsys.readouterr()
    return code, [json.loads(line) for line in out.splitlines() if line.strip()], err


def test_client_reads_and_commands_the_service(tmp_path, capsys):
    m = Mission(tmp_path, steps=4, autostart=False)
    ep = m.pair.endpoint
    try:
        with Service(m.config, session=m.pair.a) as svc:
            code, _, err = client(capsys, ep, "--timeout", "3", "estimate")   # before its first estimate
            assert code == 1 and err.count("\n") == 1, err
            assert "the service is running but has published no estimate" in err, err
            # its health as robustloc view says it: why it is degraded, and the mission
            assert "(service degraded: vehicle 1: never heard (waiting for its heartbeat); mission idle)" in err, err
            m.start_sims()
            code, (status,), _ = client(capsys, ep, "status")
            assert code == 0 and status["mission"]["state"] == "idle" and "status" in status["health"]
            code, _, err = client(capsys, ep, "mission", "pause")
            assert code == 1 and err.count("\n") == 1 and "cannot pause a idle mission" in err
            assert err.startswith("robustloc client: error: "), err   # the command's name, not the verb's
            code, (cfg,), _ = client(capsys, ep, "config", "set", "candidates=90", "criterion=uncertainty-d")
            assert code == 0 and cfg["candidates"] == 90 and cfg["criterion"] == "uncertainty-d"
            code, _, err = client(capsys, ep, "config", "set", "candidates=-1")
            assert code == 1 and "candidates" in err
            # a key given twice: refused by the client, one line, before anything is sent
            # (the service refuses such a request too; the last value must not win)
            refused = svc.core.counters["rejected.config"]
            code, _, err = client(capsys, ep, "config", "set", "candidates=45", "candidates=180")
            assert code == 1 and err.count("\n") == 1 and "names 'candidates' twice" in err, err
            # a step of 1e-400 m, which a float reads as 0 (the scenario's step): refused so too
            code, _, err = client(capsys, ep, "config", "set", "step=1e-400")
            assert code == 1 and err.count("\n") == 1 and "number '1e-400' is below a float's range" in err, err
            assert svc.core.counters["rejected.config"] == refused
            code, (cfg,), _ = client(capsys, ep, "config", "get")
            assert cfg["candidates"] == 90
            code, (mission,), _ = client(capsys, ep, "mission", "start")
            assert code == 0 and mission["state"] == "running"
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 4, 5)
            code, (est,), _ = client(capsys, ep, "estimate")
            assert Estimate.from_dict(est) == m.estimates[-1]
            # a late watcher gets the latest estimate and plan at once
            code, lines, _ = client(capsys, ep, "watch", "--count", "2")
            assert code == 0 and {line["key"] for line in lines} == {"robustloc/estimate", "robustloc/plan"}
        m.stop_sims()
    finally:
        m.close()


def test_client_without_a_service_says_where_it_looked(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert main(["client", "--zenoh-connect", ep, "--timeout", "0.5", "status"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no reply on robustloc/service/health" in err and ep in err
    assert main(["client", "--zenoh-connect", ep, "--timeout", "0.5", "estimate"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no reply on robustloc/estimate" in err, err
    assert main(["client", "--zenoh-connect", ep, "--timeout", "0.5", "mission", "pause"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("robustloc client: error: no reply on robustloc/service/mission"), err


def test_parse_changes():
    assert parse_changes(["candidates=90", "criterion=lookahead-d", "guard=false"]) == {
        "candidates": 90, "criterion": "lookahead-d", "guard": False}
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_changes(["candidates"])
    with pytest.raises(ConfigError, match="names 'candidates' twice"):
        parse_changes(["candidates=90", "candidates=90"])
    with pytest.raises(ConfigError, match="below a float's range"):
        parse_changes(["step=1e-400"])
    assert parse_changes(["step=0e-400", "covariance_budget=5e-324"]) == {"step": 0.0, "covariance_budget": 5e-324}


def test_watch_with_nothing_to_watch_says_so_or_gives_up(capsys, monkeypatch):
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert main(["client", "--zenoh-connect", ep, "watch", "--wait", "0.5"]) == 1
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err
    assert "nothing on robustloc/estimate or robustloc/plan within 0.5 s" in err and ep in err
    # without --wait it keeps waiting, saying so once after --timeout s; Ctrl-C right after
    # that line (or after 60 s without it, and the assertion below fails)

    def print_then_ctrl_c(*args, **kwargs):
        print(*args, **kwargs)
        if "still waiting" in " ".join(map(str, args)):
            raise KeyboardInterrupt

    monkeypatch.setattr(client_module, "print", print_then_ctrl_c, raising=False)
    stop = threading.Timer(60.0, lambda: signal.raise_signal(signal.SIGINT))
    stop.start()
    try:
        assert main(["client", "--zenoh-connect", ep, "--timeout", "0.3", "watch"]) == 0
    finally:
        stop.cancel()
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "within 0.3 s" in err and "still waiting" in err, err


def test_a_queryable_that_never_answers_is_one_line_not_a_traceback(capsys):
    """Zenoh answers a get whose queryable stays silent with an error reply of its own
    (payload ``Timeout``, not the service's JSON refusal): no reply, one line, exit 1."""
    from conftest import open_zenoh_pair

    pair = open_zenoh_pair()
    held = []
    try:
        q = pair.a.declare_queryable("robustloc/service/config", held.append)   # takes the query, never replies
        assert main(["client", "--zenoh-connect", pair.endpoint, "--timeout", "1.5", "config", "get"]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "no reply on robustloc/service/config" in err, err
        assert held, "the queryable was never reached"
        q.undeclare()
    finally:
        held.clear()
        pair.b.close()
        pair.a.close()
