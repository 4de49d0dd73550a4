"""Bad command lines: one line on stderr, exit 1, nothing written."""

from __future__ import annotations

import pytest

from robustloc.cli import main


@pytest.mark.parametrize("argv, says", [
    (["sim", "--seed", "-1"], "--seed"),
    (["sim", "--duration", "-2", "--no-zenoh", "--udp", "udpout:127.0.0.1:9"], "--duration"),
    (["sim", "--vehicle", "255"], "ground station"),
    (["sim", "--no-zenoh"], "--udp"),
    (["replay", "--every", "0", "nowhere.db"], "--every"),
    (["replay", "--every", "-3", "nowhere.db"], "--every"),
    (["demo", "--steps", "-5", "--out", "{tmp}/out"], "--steps"),
    (["demo", "--max-steps", "0", "--out", "{tmp}/out"], "--steps"),
    (["demo", "--out", "{tmp}/afile/x"], "in the way"),
    (["demo", "--criterion", "greedy-d", "--out", "{tmp}/out"], "unknown rule"),
    (["serve", "--criterion", "lookahead-d", "--candidates", "100000", "--journal", "{tmp}/j.db"], "budget"),
    (["compare", "--strategies", "bogus", "--out", "{tmp}/out"], "unknown rule"),
])
def test_bad_command_lines_are_one_line_errors_and_write_nothing(tmp_path, capsys, argv, says):
    (tmp_path / "afile").write_text("")
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and says in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
