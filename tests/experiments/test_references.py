"""experiments.references: the references that learn nothing on every scenario's test episodes, the command's
outputs and errors, and the air-combat benchmark's calibration (issue 30) checked on the first test episodes."""

from __future__ import annotations

import json

import pytest

from experiments.references.command import main

pytestmark = pytest.mark.timeout(300)


@pytest.mark.jsbsim
def test_the_aircombat_command_writes_its_table(tmp_path, capsys):
    argv = ["--domain", "aircombat", "--scenarios", "easy-close", "--references", "noop", "missile-when-valid"]
    table = main([*argv, "--episodes", "3", "--workers", "0", "--out-dir", str(tmp_path)])
    saved = json.loads((tmp_path / "references_aircombat.json").read_text())
    assert saved["table"] == json.loads(json.dumps(table)) and saved["config"]["episodes"] == 3
    noop, eager = table["easy-close"]["noop"], table["easy-close"]["missile-when-valid"]
    assert noop["episodes"] == 3 and noop["success"] == 0.0 and noop["missiles_fired"] == 0
    assert eager["missiles_fired"] > 0 and sum(eager["end_causes"].values()) == 3
    low, high = eager["success_ci95"]
    assert 0 <= low <= eager["success"] <= high <= 1
    out = capsys.readouterr().out
    assert "easy-close (3 test episodes)" in out and "missile-when-valid" in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--references", "ace"], "unknown aircombat reference 'ace'"),
        (["--scenarios", "impossible"], "unknown aircombat scenario 'impossible'"),
        (["--domain", "maze", "--references", "pursuer"], "unknown maze reference 'pursuer'"),
        (["--episodes", "0"], "episodes must be >= 1"),
    ],
)
def test_bad_values_exit_2_naming_them(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as stopped:
        main([*argv, "--out-dir", str(tmp_path)])
    assert stopped.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "references_aircombat.json").exists()


def test_the_maze_references_order_random_below_the_follower_below_the_oracle(tmp_path):
    table = main(["--domain", "maze", "--scenarios", "easy", "--episodes", "64", "--out-dir", str(tmp_path)])
    easy = table["easy"]
    assert easy["random"]["success"] < easy["follower"]["success"] <= easy["oracle"]["success"]
    assert easy["oracle"]["oracle_known"] == 1.0 and easy["oracle"]["time_to_goal"] <= easy["follower"]["time_to_goal"]
    assert easy["follower"]["boosts_used"] == easy["follower"]["penetrations_used"] == 0  # it never uses an option
    assert (tmp_path / "references_maze.json").exists()
    # the sweep report shows them beside Table I, for the sweep's own scenarios only
    from experiments.sweep import plan as sweep_plan
    from experiments.sweep import report as sweep_report

    cells = [sweep_plan.Cell("maze", s, "tart", None) for s in ("easy", "hard")]
    numbers, lines = sweep_report.reference_lines(tmp_path, "maze", cells)
    assert list(numbers) == ["easy"] and numbers["easy"] == json.loads(json.dumps(easy))
    assert lines[2] == "| reference | easy |" and lines[4].startswith("| random | ") and len(lines) == 8
    assert sweep_report.reference_lines(tmp_path, "aircombat", cells) is None  # no file, no block


@pytest.mark.jsbsim
def test_the_aircombat_benchmark_tells_skill_from_chance_on_the_first_test_episodes():
    """The calibration of issue 30 on the first 16 of the 64 test episodes it was set on. All 64
    (`python -m experiments.references --domain aircombat`, 2-core AMD EPYC, 2026-12-21): random 0.047 / 0.016 /
    0.047 (Easy / Medium / Hard), noop 0 / 0 / 0, expert 1.000 / 0.625 / 0.453; the first 16: random 1 / 0 / 0,
    noop 0 / 0 / 0, expert 16 / 10 / 6 of 16. A change of the rules, the scenarios or the pilots that lets chance
    win, or that removes the ladder Easy > Medium > Hard, fails here."""
    from experiments.references.aircombat import measure_aircombat

    table = measure_aircombat(("easy", "medium", "hard"), ("random", "noop", "expert"), 16, workers=0)
    for scenario, rows in table.items():
        assert rows["random"]["success"] <= 2 / 16, (scenario, rows["random"])
        assert rows["noop"]["success"] == 0.0, (scenario, rows["noop"])
        assert rows["expert"]["success"] >= rows["random"]["success"] + 0.25, (scenario, rows["expert"])
    expert = [table[s]["expert"]["success"] for s in ("easy", "medium", "hard")]
    assert expert[0] >= 0.9 and expert[1] >= 0.4 and expert[2] >= 0.2, expert
    assert expert[0] > expert[1] > expert[2], expert
