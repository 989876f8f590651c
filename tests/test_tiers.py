"""The tiers themselves (tests/tiers.py), in a pytest run of their own: order, and the fast tier's guard."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

INNER = '''
import subprocess, sys, time
import pytest

@pytest.mark.process
def test_process_may_sleep_and_spawn():
    time.sleep(0.01)
    subprocess.run([sys.executable, "-c", "pass"], check=True)

@pytest.mark.slow
def test_slow():
    pass

def test_fast():
    pass

def test_fast_but_sleeps():
    time.sleep(0.01)

def test_fast_but_spawns():
    subprocess.run([sys.executable, "-c", "pass"])
'''


@pytest.mark.process
def test_fast_tier_runs_first_and_refuses_processes_and_sleeps(pytester: pytest.Pytester,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    pytester.makeini("[pytest]\nmarkers =\n    slow: s\n    process: p\n")
    pytester.makepyfile(test_inner=INNER)
    result = pytester.runpytest_subprocess("-p", "tiers", "-v", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=3, failed=2)
    ran = [line.split("::")[1].split()[0] for line in result.outlines if line.startswith("test_inner.py::")]
    assert ran == ["test_fast", "test_fast_but_sleeps", "test_fast_but_spawns", "test_slow",
                   "test_process_may_sleep_and_spawn"]
    result.stdout.fnmatch_lines(["*test_fast_but_sleeps sleeps: mark it @pytest.mark.process*",
                                 "*test_fast_but_spawns starts a process: mark it @pytest.mark.process*",
                                 "tiers: fast 3 tests *, slow 1 tests *, process 1 tests *"])
