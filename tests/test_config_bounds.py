"""Every duration setting has a finite range: a value past it (a heartbeat timeout of
1e308 s would never declare a vehicle lost) is one line naming the key, its unit and its
range, exit 1, nothing written; both ends of the range are accepted."""

from __future__ import annotations

import pytest

from robustloc.cli import main
from robustloc.errors import ConfigError
from robustloc.service.config import DURATIONS, ServiceConfig


@pytest.mark.parametrize("name", sorted(DURATIONS))
@pytest.mark.parametrize("value", [1e308, 1e9, "past"])
def test_a_duration_past_its_range_is_one_line_and_writes_nothing(tmp_path, capsys, name, value):
    positive, hi = DURATIONS[name]
    v = hi * 1.001 if value == "past" else value
    (tmp_path / "service.toml").write_text(f"[service]\n{name} = {v!r}\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(["serve", "--config", str(tmp_path / "service.toml"), "--journal", str(tmp_path / "j.db")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    assert name in err[0] and f"{hi:g}] s" in err[0] and ("(0" if positive else "[0") in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("name", sorted(DURATIONS))
def test_both_ends_of_a_durations_range_are_accepted_and_zero_only_where_it_means_off(name):
    positive, hi = DURATIONS[name]
    assert getattr(ServiceConfig(**{name: hi}), name) == hi
    if positive:
        with pytest.raises(ConfigError, match=name):
            ServiceConfig(**{name: 0.0})
    else:
        assert getattr(ServiceConfig(**{name: 0.0}), name) == 0.0
    with pytest.raises(ConfigError, match=name):
        ServiceConfig(**{name: -1.0})


@pytest.mark.parametrize("value", [0, 256, -1])
def test_an_autopilot_component_past_1_to_255_is_one_line_and_writes_nothing(tmp_path, capsys, value):
    (tmp_path / "service.toml").write_text(f"[service]\nautopilot_component = {value}\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(["serve", "--config", str(tmp_path / "service.toml"), "--journal", str(tmp_path / "j.db")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and f"autopilot_component must be in 1..255, got {value}" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert ServiceConfig(autopilot_component=1).autopilot_component == 1
    assert ServiceConfig(autopilot_component=255).autopilot_component == 255
