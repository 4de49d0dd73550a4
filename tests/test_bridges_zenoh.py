"""ZenohSettings / make_config / open_session and their CLI helpers."""

from __future__ import annotations

import argparse
import json
import threading

import pytest
from conftest import free_port

from robustloc.bridges.zenoh_session import (
    ZenohSettings, add_zenoh_arguments, make_config, open_session, settings_from_args,
)
from robustloc.errors import ConfigError, TransportError


def test_defaults_are_peer_no_scouting_no_endpoints():
    conf = make_config(ZenohSettings())
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == []


def test_bad_settings_rejected():
    with pytest.raises(ConfigError, match="mode"):
        ZenohSettings(mode="mesh")
    with pytest.raises(ConfigError, match="locator"):
        ZenohSettings(listen=("127.0.0.1:7447",))
    with pytest.raises(ConfigError, match="does not exist"):
        make_config(ZenohSettings(config_file="/nonexistent/zenoh.json5"))


def test_config_file_replaces_defaults(tmp_path, monkeypatch):
    port = free_port()
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } },\n'
                    f'  listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}  // JSON5 comment\n')
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    settings = ZenohSettings.from_env(listen=("tcp/127.0.0.1:1",))
    assert settings.config_file == str(path)
    conf = make_config(settings)
    assert json.loads(conf.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    path.write_text("{ mode: 3 ")
    with pytest.raises(ConfigError, match="invalid"):
        make_config(settings)


def test_cli_arguments():
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    args = parser.parse_args(["--zenoh-listen", "tcp/127.0.0.1:7000", "--zenoh-connect", "tcp/127.0.0.1:7001",
                              "--zenoh-connect", "tcp/127.0.0.1:7002", "--zenoh-mode", "client"])
    s = settings_from_args(args, env={})
    assert s == ZenohSettings(mode="client", listen=("tcp/127.0.0.1:7000",),
                              connect=("tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"))
    s = settings_from_args(parser.parse_args([]), env={"ZENOH_CONFIG": "/etc/z.json5"})
    assert s.config_file == "/etc/z.json5"


def test_two_sessions_talk_over_loopback():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = threading.Event()
    with open_session(ZenohSettings(listen=(endpoint,))) as a, open_session(ZenohSettings(connect=(endpoint,))) as b:
        sub = a.declare_subscriber("test/hello", lambda s: got.set() if s.payload.to_bytes() == b"hi" else None)
        pub = b.declare_publisher("test/hello")
        for _ in range(100):  # until the subscription has propagated
            pub.put(b"hi")
            if got.wait(0.05):
                break
        assert got.is_set()
        sub.undeclare()


def test_port_in_use_is_a_transport_error():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohSettings(listen=(endpoint,))):
        with pytest.raises(TransportError):
            open_session(ZenohSettings(listen=(endpoint,)))
