"""A value of the wrong type is refused as what it is: ``step = "1"`` in a scenario file is
"step must be a number, got the string '1'", not a number out of range. Every loader says
it so (robustloc.errors.kind_text): scenario files as the comparison and the service read
them, service config files, a live change on the real ``service/config`` queryable; one
line, a ConfigError, nothing written."""

from __future__ import annotations

import datetime
import re
from dataclasses import fields

import pytest

from robustloc.cli import main
from robustloc.errors import ConfigError, kind_text, refused_text
from robustloc.scenario_files import NUMERIC_KEYS, TRUTH_KEYS, load_mission
from robustloc.service.config import LIST_ITEMS, ServiceConfig, load_config, setting_names
from robustloc.sim.scenarios import load_scenario

#: TOML values of each kind, and how a type error names them
WRONG = [('"1"', "the string '1'"), ("true", "the boolean true"), ("[1]", "the list [1]"),
         ("{a = 1}", "the table {'a': 1}"), ("1979-05-27", "the date-time 1979-05-27")]


@pytest.mark.parametrize("value, text", [
    ("1", "the string '1'"), (True, "the boolean true"), (False, "the boolean false"), (2.5, "the number 2.5"),
    (3, "the number 3"), ([1, "2"], "the list [1, '2']"), ((1, 2), "the list [1, 2]"), ({"a": 1}, "the table {'a': 1}"),
    (None, "null"), (datetime.datetime(1979, 5, 27, 7, 32), "the date-time 1979-05-27T07:32:00"),
    (datetime.time(7, 32), "the date-time 07:32:00"), (b"x", "b'x', of type bytes"),
])
def test_kind_text_names_the_kind_then_the_value(value, text):
    assert kind_text(value) == text


def test_kind_text_in_jsons_words_calls_a_table_an_object_and_nothing_else_differs():
    assert kind_text({"a": 1}, json=True) == "the object {'a': 1}"
    assert refused_text({"a": 1}, str, json=True) == "the object {'a': 1}" and refused_text("x", str, json=True) == "'x'"
    for value in ("1", True, 2.5, [1], None):
        assert kind_text(value, json=True) == kind_text(value)


def test_kind_text_keeps_a_long_value_to_one_short_line():
    text = kind_text("x\n" * 500)
    assert text.startswith("the string 'x\\nx") and text.endswith("(1502 characters)") and "\n" not in text
    assert len(text) < 120


def test_refused_text_shows_a_wrong_value_plainly_and_names_a_wrong_type():
    assert refused_text("normal", str) == "'normal'" and refused_text(1, str) == "the number 1"
    assert refused_text(-3, (int, float)) == "-3" and refused_text("3", (int, float)) == "the string '3'"
    assert refused_text(True, (int, float)) == "the boolean true" and refused_text(True, bool) == "True"


@pytest.mark.parametrize("key", sorted(NUMERIC_KEYS))
@pytest.mark.parametrize("value, kind", WRONG)
def test_a_numeric_scenario_key_of_the_wrong_type_is_named_as_such(tmp_path, key, value, kind):
    path = tmp_path / "s.toml"
    path.write_text(f"{key} = {value}\n")
    with pytest.raises(ConfigError) as refused:
        load_scenario(path)
    assert str(refused.value) == f"scenario file {path}: {key} must be a number, got {kind}"
    if key in TRUTH_KEYS:     # the service's reader skips the truth unread
        assert load_mission(path).name == "s"
    else:
        with pytest.raises(ConfigError) as refused:
            load_mission(path)
        assert str(refused.value) == f"scenario file {path}: {key} must be a number, got {kind}"


@pytest.mark.parametrize("text, says", [
    ('steps = "120"', "steps must be an integer, got the string '120'"),
    ("steps = true", "steps must be an integer, got the boolean true"),
    ("steps = 12.5", "steps must be an integer in 1..2147483647, got 12.5"),
    ('source = ["0", 1]', "source must be two finite numbers within ±1e7 m, got the list ['0', 1]"),
    ('source = "0, 1"', "source must be two finite numbers within ±1e7 m, got the string '0, 1'"),
    ("start = [1e8, 0]", "start must be two finite numbers within ±1e7 m, got [100000000.0, 0]"),
    ('vehicles = "two"', "vehicles must be a list of tables {start = [x, y], start_heading_deg = h, "
                         "compass_bias_deg = b}, got the string 'two'"),
    ("vehicles = [3]", "vehicles: vehicle 2 must be a table {start = [x, y], start_heading_deg = h, "
                       "compass_bias_deg = b}, got the number 3"),
    ('vehicles = [{start = [true, 1]}]', "vehicles: vehicle 2: start must be two finite numbers within "
                                         "±1e7 m, got the list [True, 1]"),
    ('vehicles = [{start = [1, 1], compass_bias_deg = "2"}]',
     "vehicles: vehicle 2: compass_bias_deg must be a number, got the string '2'"),
    ("name = 3", "name must be a string, got the number 3"),
    ("sensor_frame = 2", "sensor_frame must be one of world, body, got the number 2"),
    ('sensor_frame = "north-up"', "sensor_frame must be one of world, body, got 'north-up'"),
    ("bearing_noise = 1", "bearing_noise must be one of uniform, gaussian, student-t, got the number 1"),
    ('bearing_noise = "cauchy"', "bearing_noise must be one of uniform, gaussian, student-t, got 'cauchy'"),
    ("outlier_burst = 2.5", "outlier_burst must be an integer in [1, 1000] bearings, got 2.5"),
    ("bearing_bound_deg = 70.0\nbearing_noise_scale = 2.0", "bearing_noise_scale 2 makes the true bearing std "
                                                           "80.8 deg, above 45 deg"),
    ("vehicles = [{start = [0, 1]}]", "vehicles: vehicle 2: start must differ from source by at least 1e-9 m, got 0 m"),
])
def test_the_scenarios_other_keys_of_the_wrong_type_are_named_as_such(tmp_path, text, says):
    """Each error names the file first, then the key (not "scenario 's'" or "mission 's'",
    the names of a scenario or a mission built in code); the service's reader of the
    mission keys says the same."""
    path = tmp_path / "s.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError) as refused:
        load_scenario(path)
    assert str(refused.value) == f"scenario file {path}: {says}"
    if not {line.split(" = ")[0] for line in text.splitlines()} & set(TRUTH_KEYS):
        with pytest.raises(ConfigError) as refused:
            load_mission(path)
        assert str(refused.value) == f"scenario file {path}: {says}"


def test_a_scenario_or_mission_built_in_code_is_named_by_its_name_and_a_files_context_is_not_kept():
    """Outside a file the errors name the scenario or the mission; the file's context is no
    field of either: a scenario read from a file equals the one built with its keys."""
    from robustloc.graphs.mission import MissionModel
    from robustloc.sim.scenarios import Scenario

    with pytest.raises(ConfigError, match=r"^scenario 's': bearing_noise must be one of .*, got 'cauchy'$"):
        Scenario(name="s", bearing_noise="cauchy")
    with pytest.raises(ConfigError, match=r"^mission 'm': bearing_noise must be one of .*, got 'cauchy'$"):
        MissionModel(name="m", bearing_noise="cauchy")
    assert "where" not in {f.name for f in fields(Scenario)}


def test_a_scenario_read_from_a_file_equals_the_one_built_in_code(tmp_path):
    from robustloc.sim.scenarios import Scenario

    path = tmp_path / "s.toml"
    path.write_text('name = "s"\noutlier_rate = 0.3\nsteps = 7\n')
    assert load_scenario(path) == Scenario(name="s", outlier_rate=0.3, steps=7)


def test_a_comparison_and_a_service_refuse_a_string_step_in_one_line_writing_nothing(tmp_path, capsys):
    scenario = tmp_path / "s.toml"
    scenario.write_text('step = "1"\n')
    says = f"scenario file {scenario}: step must be a number, got the string '1'"
    assert main(["compare", "--scenario", str(scenario), "--runs", "2", "--steps", "3",
                 "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert main(["serve", "--scenario", str(scenario), "--journal", str(tmp_path / "j.db")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


@pytest.mark.parametrize("section, text, says", [
    ("service", 'step = "1"', "step must be a number, got the string '1'"),
    ("service", "step = true", "step must be a number, got the boolean true"),
    ("service", "candidates = 3.5", "candidates must be an integer, got the number 3.5"),
    ("service", 'candidates = "360"', "candidates must be an integer, got the string '360'"),
    ("service", 'refine = "yes"', "refine must be true or false, got the string 'yes'"),
    ("service", "criterion = 3", "criterion must be a string, got the number 3"),
    ("service", "prefix = 1979-05-27T07:32:00", "prefix must be a string, got the date-time 1979-05-27T07:32:00"),
    ("service", 'vehicles = "1"', "vehicles must be a list, got the string '1'"),
    ("service", 'vehicles = [1, "2"]', "vehicles[1] must be an integer, got the string '2'"),
    ("service", "vehicles = [1.0]", "vehicles[0] must be an integer, got the number 1.0"),
    ("zenoh", "listen = [7447]", "zenoh_listen[0] must be a string, got the number 7447"),
    ("zenoh", "connect = [{port = 7447}]", "zenoh_connect[0] must be a string, got the table {'port': 7447}"),
])
def test_a_service_setting_of_the_wrong_type_is_named_as_such_in_one_line_writing_nothing(tmp_path, capsys,
                                                                                        section, text, says):
    (tmp_path / "service.toml").write_text(f"[{section}]\n{text}\n")
    code = main(["serve", "--config", str(tmp_path / "service.toml"), "--journal", str(tmp_path / "j.db")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and err[0].endswith(says), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["service.toml"]
    with pytest.raises(ConfigError, match=f"^{re.escape(says)}$"):
        load_config(tmp_path / "service.toml")


def test_every_list_setting_says_the_type_of_its_entries():
    lists = {f.name for f in fields(ServiceConfig) if f.name in setting_names() and isinstance(f.default, tuple)}
    assert lists == set(LIST_ITEMS)
    ok = load_config(overrides={"vehicles": [3, 4], "zenoh_listen": ["tcp/127.0.0.1:7447"]})
    assert (ok.vehicles, ok.zenoh_listen) == ((3, 4), ("tcp/127.0.0.1:7447",))


def test_a_live_change_of_the_wrong_type_is_refused_as_such_counted_and_changes_nothing(tmp_path):
    """Over a real Zenoh pair: ``{"step": "1"}`` on ``service/config`` is answered ``ok:
    false`` with the type error, counted ``rejected.config`` with its reason, journaled
    nowhere (the real SQLite file), and the config is as it was."""
    from conftest import journal_event_count, open_zenoh_pair, query_json, wait_service_reachable, wait_until

    from robustloc.bridges import keys
    from robustloc.service.daemon import Service

    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    key = keys.service_queryable("robustloc", "config")
    try:
        with Service(config, session=pair.a) as svc:
            wait_service_reachable(pair.b, names=("config",))
            rows = journal_event_count(config.journal, "config")
            for change, says in (({"step": "1"}, "step must be a number, got the string '1'"),
                                 ({"candidates": True}, "candidates must be an integer, got the boolean true"),
                                 ({"guard": None}, "guard must be true or false, got null")):
                reply = query_json(pair.b, key, change)
                assert reply["ok"] is False and reply["error"] == says, (change, reply)
            c = svc.core.counters
            assert wait_until(lambda: c["rejected.config"] == 3, 10), dict(c)
            assert [r.reason for r in svc.core.rejections][-3:] == [
                "step must be a number, got the string '1'", "candidates must be an integer, got the boolean true",
                "guard must be true or false, got null"]
            assert journal_event_count(config.journal, "config") == rows
            assert svc.core.config.runtime_dict() == config.runtime_dict()
    finally:
        pair.b.close()
        pair.a.close()


def test_an_empty_vehicles_list_is_the_one_robot_scenario(tmp_path):
    """``vehicles`` lists vehicles 2..N, so an empty list adds none: the scenario without the
    key (docs/configuration.md), not an error."""
    (tmp_path / "s.toml").write_text('source = [0.0, 1.0]\n')
    (tmp_path / "empty.toml").write_text('name = "s"\nsource = [0.0, 1.0]\nvehicles = []\n')
    one, empty = load_scenario(tmp_path / "s.toml"), load_scenario(tmp_path / "empty.toml")
    assert empty == one and empty.n_vehicles == 1 and "vehicles" not in empty.file_keys()
