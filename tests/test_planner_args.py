"""One planner argument group for run, eval, search and adapt (dexmpc/cli/planner_args.py), and
eval's planner flags reaching every episode."""

from __future__ import annotations

import json

import pytest
from conftest import one_error_line

from dexmpc.cli.main import build_parser, main
from dexmpc.cli.planner_args import PLANNER_FLAGS

COMMANDS = ("run", "eval", "search", "adapt")


def _planner_flag_helps(command: str) -> dict[str, str]:
    parser = build_parser()._subparsers._group_actions[0].choices[command]
    flags = {f"--{flag.replace('_', '-')}" for flag in PLANNER_FLAGS} | {"--planner-temperature"}
    return {
        option.replace("--planner-temperature", "--temperature"): action.help
        for action in parser._actions
        for option in action.option_strings
        if option in flags and not (command == "adapt" and option == "--temperature")
    }


@pytest.mark.parametrize("command", COMMANDS[1:])
def test_every_command_has_runs_planner_flags_with_runs_help(command):
    assert _planner_flag_helps(command) == _planner_flag_helps("run")


def test_eval_planner_flags_reach_every_episode(tmp_path):
    out = tmp_path / "eval"
    argv = ["eval", "--tasks", "flipping", "--duration", "0.1", "--workers", "1", "--out", str(out)]
    assert main([*argv, "--planner", "mppi", "--temperature", "2"]) == 0
    planner = json.loads((out / "results.json").read_text())["flipping"]["config"]["planner"]
    assert (planner["name"], planner["temperature"]) == ("mppi", 2.0)


def test_eval_checks_the_planner_settings_before_any_episode(tmp_path, capsys):
    argv = ["eval", "--tasks", "rolling", "--planner", "cem", "--elites", "30", "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "the elite count must be at most K" in one_error_line(capsys.readouterr().err)
