"""The tiers of the suite (markers registered in pyproject.toml).

An unmarked test is in the fast tier: pure, no processes, no Zenoh sessions, no sleeps; it runs first.
``slow`` tests are pure but expensive (the big hands' extractions); ``process`` tests start processes, open
Zenoh sessions or wait on the clock, and run last. ``python -m pytest -q`` runs all three in that order;
``-m "not slow and not process"`` runs the fast tier alone.

The suite runs on one pytest-xdist worker per core idle when it starts (``-n auto`` in pyproject.toml; ``-n 0`` for
one process): most of the process tier waits on clocks, goals paced by joint velocities and other processes, so
one process leaves a quiet machine's second core idle a third of the time; on a busy machine a second worker
would only double the load the timing tests run under. A worker takes one file's tests of one tier at a time, in
the tiers' order: the fast tier is dealt out first, and a module's stack or cache serves all of its tests.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import time
from collections.abc import Callable, Generator
from pathlib import Path

import pytest
import zenoh

TIERS = ("slow", "process")  # after the fast (unmarked) tier, in this order
TIER_NAMES = ("fast", *TIERS)  # by tier()


def tier(item: pytest.Item) -> int:
    """0 for the fast tier, else 1 + the index of the last tier the test is marked with."""
    return max((i + 1 for i, name in enumerate(TIERS) if item.get_closest_marker(name)), default=0)


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: the cores idle over half a second now, rounded, at least one."""
    cores = len(os.sched_getaffinity(0))
    return max(1, min(cores, round(cores * idle_fraction(0.5))))


def idle_fraction(seconds: float) -> float:
    """The share of CPU time all cores spent idle (or waiting on I/O) over ``seconds`` (Linux's /proc/stat); 1.0
    where that cannot be read."""
    def times() -> list[int]:
        return [int(t) for t in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]

    try:
        before = times()
        time.sleep(seconds)
        after = times()
    except (OSError, ValueError):
        return 1.0
    spent = [b - a for a, b in zip(before, after, strict=True)]
    return (spent[3] + spent[4]) / max(sum(spent), 1)  # idle, iowait


def pytest_sessionstart(session: pytest.Session) -> None:
    """Let libraries do their once-per-machine setup before any test: on a fresh machine (a new HOME), matplotlib
    builds its font cache by running `fc-list` at its first import, which would fail the first fast test that
    draws as one that "starts a process"."""
    with contextlib.suppress(ImportError):
        import matplotlib.font_manager  # noqa: F401


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=tier)  # stable: within a tier, the files' order
    for item in items:  # pytest-xdist's unit of work (--dist loadgroup): one file's tests of one tier
        item.add_marker(pytest.mark.xdist_group(f"{TIER_NAMES[tier(item)]}:{item.path.name}"))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A fast-tier test that starts a process, opens a Zenoh session or sleeps fails, saying so: the fast tier
    stays pure (and fast) without anyone having to remember it."""
    if tier(item) != 0:
        return
    patch = pytest.MonkeyPatch()
    item.stash[_PURITY] = patch

    def refuse(what: str) -> Callable[..., None]:
        def refused(*_args: object, **_kwargs: object) -> None:
            __tracebackhide__ = True
            raise ImpureFastTest(f"{item.nodeid} {what}: mark it @pytest.mark.process")
        return refused

    patch.setattr(subprocess.Popen, "__init__", refuse("starts a process"))
    patch.setattr(zenoh, "open", refuse("opens a Zenoh session"))
    patch.setattr(time, "sleep", refuse("sleeps"))


def pytest_runtest_teardown(item: pytest.Item) -> None:
    patch = item.stash.get(_PURITY, None)
    if patch is not None:
        patch.undo()


class ImpureFastTest(AssertionError):
    """A test in the fast tier did what only the process tier may."""


_PURITY = pytest.StashKey[pytest.MonkeyPatch]()


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Each tier's test count and summed test time, to keep the fast tier's budget (< 60 s) visible, and the
    number of workers the suite ran on."""
    totals: dict[int, list[float]] = {}
    for reports in terminalreporter.stats.values():
        for report in reports:
            if isinstance(report, pytest.TestReport):
                entry = totals.setdefault(getattr(report, "tier", 0), [0, 0.0])
                entry[0] += report.when == "call"
                entry[1] += report.duration
    line = ", ".join(f"{TIER_NAMES[t]} {int(n)} tests {s:.1f} s" for t, (n, s) in sorted(totals.items()))
    workers = terminalreporter.config.getoption("numprocesses", None) or 0  # -n auto resolved: idle cores
    ran_on = f"{workers} worker{'s' * (workers > 1)}" if workers else "one process"
    if line:
        terminalreporter.write_line(f"tiers: {line}; {ran_on}")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, pytest.TestReport,
                                                                                           pytest.TestReport]:
    report: pytest.TestReport = yield
    report.tier = tier(item)  # type: ignore[attr-defined]
    return report
