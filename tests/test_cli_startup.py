"""What a fresh `zee` process imports before it runs a command: only that command's modules."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys

import pytest

from zee.cli import parser as cli

HEAVY = ("numpy", "mcap", "pinocchio", "coal", "mujoco", "matplotlib", "viser", "zstandard", "lz4")


@pytest.mark.parametrize("module", sorted(cli.PLUGGED_COMMANDS))
def test_each_plugged_module_adds_the_commands_the_table_gives_it(module: str) -> None:
    sub = argparse.ArgumentParser().add_subparsers()
    importlib.import_module(module).add_commands(sub)
    assert tuple(sub.choices) == cli.PLUGGED_COMMANDS[module]


def commands_of(parser: argparse.ArgumentParser) -> list[str]:
    return list(next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices)


def test_help_and_a_word_that_is_no_command_see_every_command_in_order() -> None:
    every = commands_of(cli.build_parser())
    assert commands_of(cli.build_parser("no-such-command")) == every
    assert {c for commands in cli.PLUGGED_COMMANDS.values() for c in commands} <= set(every)
    assert commands_of(cli.build_parser("grasp")) == [c for c in every if c in commands_of(cli.build_parser("hands"))]


def imported_by(*argv: str) -> list[str]:
    """The heavy packages and plugged modules a fresh process has imported once `zee ARGV` has parsed."""
    probe = (f"import json, sys, zee.cli\ntry:\n    zee.cli.main({list(argv)!r})\nexcept SystemExit:\n    pass\n"
             f"heavy = {HEAVY!r}\nplugged = {sorted(cli.PLUGGED_COMMANDS)!r}\n"
             "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in heavy or m in plugged)), "
             "file=sys.stderr)")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    return json.loads(run.stderr.strip().splitlines()[-1])


@pytest.mark.process
def test_a_client_command_imports_neither_the_other_commands_nor_numpy() -> None:
    assert imported_by("grasp", "--help") == []
    assert imported_by("actions", "--help") == []
    assert "zee.fleet" in imported_by("health", "--help")  # a plugged command: its module, still
