"""Shared fixtures: the hand corpus (from $ZEE_HANDS or ../shared/hands), cached extractions, and the tiers.

Tiers (registered in pyproject.toml): an unmarked test is in the fast tier — pure, no processes, no Zenoh
sessions, no sleeps — and runs first; ``slow`` tests are pure but expensive (big extractions, physics);
``process`` tests start processes, open Zenoh sessions or wait on the clock. ``python -m pytest -q`` runs all
three in that order; ``-m "not slow and not process"`` runs the fast tier alone.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator
from functools import cache
from pathlib import Path

import msgspec
import pytest
import zenoh
from _pytest.mark import ParameterSet

from schemas import ActionCatalog
from services.extractor.extract import Extraction, extract
from zee import bus, credentials
from zee.catalog_io import write_catalog
from zee.hands import bundled
from zee.model import HandModel

ROOT = Path(__file__).resolve().parents[1]
CORPUS = Path(os.environ.get("ZEE_HANDS", ROOT.parent / "shared" / "hands"))
CORPUS_HANDS = ["schunk", "robotiq_2f_140", "robotiq_3f", "qbhand", "heri_II",
                "test_ee", "test_ee_spread", "two_finger", "two_finger_mimic"]


TIERS = ("slow", "process")  # after the fast (unmarked) tier, in this order


def tier(item: pytest.Item) -> int:
    """0 for the fast tier, else 1 + the index of the last tier the test is marked with."""
    return max((i + 1 for i, name in enumerate(TIERS) if item.get_closest_marker(name)), default=0)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=tier)  # stable: within a tier, the files' order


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
    """Each tier's test count and summed test time, to keep the fast tier's budget (< 60 s) visible."""
    totals: dict[int, list[float]] = {}
    for reports in terminalreporter.stats.values():
        for report in reports:
            if isinstance(report, pytest.TestReport):
                entry = totals.setdefault(getattr(report, "tier", 0), [0, 0.0])
                entry[0] += report.when == "call"
                entry[1] += report.duration
    names = ("fast", *TIERS)
    line = ", ".join(f"{names[t]} {int(n)} tests {s:.1f} s" for t, (n, s) in sorted(totals.items()))
    if line:
        terminalreporter.write_line(f"tiers: {line}")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[pytest.TestReport]:
    report: pytest.TestReport = yield
    report.tier = tier(item)  # type: ignore[attr-defined]
    return report


def corpus_files(name: str) -> tuple[Path, Path]:
    if not CORPUS.is_dir():
        pytest.skip(f"hand corpus not found at {CORPUS} (set ZEE_HANDS)")
    return CORPUS / name / f"{name}.urdf", CORPUS / name / f"{name}.srdf"


def hand_files(name: str) -> tuple[Path, Path]:
    """A corpus hand, or a bundled one (`bundled:<name>`)."""
    if name.startswith("bundled:"):
        return bundled()[name.removeprefix("bundled:")]
    return corpus_files(name)


@cache
def load_hand(name: str) -> HandModel:
    return HandModel(*hand_files(name))


@cache
def extraction(name: str, reference: bool = False) -> Extraction:
    """The hand's extraction with the default rules, or the reference framework's literal ones."""
    return extract(load_hand(name), reference_rules=reference)


def catalog(name: str, hand_id: str | None = None) -> ActionCatalog:
    """The hand's cached extraction as a catalog of its own (a test may change it) served under ``hand_id``:
    an id changes nothing but the catalog's ``hand``."""
    own = msgspec.msgpack.decode(msgspec.msgpack.encode(extraction(name).catalog), type=ActionCatalog)
    return own if hand_id is None else msgspec.structs.replace(own, hand=hand_id)


def seeded_catalogs(directory: Path, hands: dict[str, str]) -> Path:
    """``directory`` holding the cached catalog of each hand (hand id -> corpus or ``bundled:`` name), as an
    extractor started with ``--catalogs directory`` writes it and then reads it instead of extracting again:
    a big hand's extraction is paid once per test session, not once per service that serves it."""
    for hand_id, name in hands.items():
        write_catalog(catalog(name, hand_id), directory)
    return directory


ALL_HANDS = CORPUS_HANDS + [f"bundled:{n}" for n in bundled()]
# Hands whose extraction alone takes seconds of CPU (the SVH ~14 s): tests that need one are in the slow tier.
SLOW_HANDS = frozenset({"schunk", "qbhand", "heri_II", "shadow", "allegro"})


def tiered(names: Iterable[str]) -> list[ParameterSet | str]:
    """Hand names (corpus, ``bundled:`` or ``wild:``) as test parameters, the slow hands marked ``slow``."""
    return [pytest.param(n, marks=pytest.mark.slow) if n.removeprefix("wild:") in SLOW_HANDS else n for n in names]


def eventually(check: Callable[[], bool], timeout: float = 3.0, step: float = 0.01) -> bool:
    """Poll ``check`` until it is true or ``timeout`` passes (declarations propagate asynchronously)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(step)
    return check()


@pytest.fixture(scope="session", autouse=True)
def state_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Services started by the tests keep their state (the commander's journal) apart from the user's."""
    yield from _session_env(tmp_path_factory, "zee-state", "ZEE_STATE_DIR")


@pytest.fixture(scope="session", autouse=True)
def zee_config_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The embedded mesh's credentials live in a directory of the test run, never in ~/.config/zee;
    every process a test starts inherits it."""
    yield from _session_env(tmp_path_factory, "zee-config", credentials.ENV_CONFIG_DIR)


def _session_env(factory: pytest.TempPathFactory, name: str, variable: str) -> Iterator[Path]:
    """A fresh directory named in the environment variable for the whole test session."""
    path = factory.mktemp(name)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(variable, str(path))
        yield path


@pytest.fixture
def port() -> int:
    return bus.free_port()


@pytest.fixture
def pair(port: int) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peers in this process on loopback: ``a`` listens on ``port``, ``b`` connects to it."""
    with (
        bus.open_session(bus.peer_config([bus.loopback(port)])) as a,
        bus.open_session(bus.peer_config(connect=[bus.loopback(port)])) as b,
    ):
        assert eventually(lambda: len(b.info.peers_zid()) == 1)
        yield a, b
