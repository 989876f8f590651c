"""Shared fixtures: the hand corpus (from $ZEE_HANDS or ../shared/hands), cached extractions and catalogs,
stacks of services; the tiers are tests/tiers.py's."""

from __future__ import annotations

import os
import random
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path

import msgspec
import pytest
import zenoh
from _pytest.mark import ParameterSet

from schemas import ActionCatalog
from zee import bus, credentials
from zee.catalog.files import write_catalog
from zee.extraction.extract import Extraction, extract
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.stack import Stack

ROOT = Path(__file__).resolve().parents[1]
CORPUS = Path(os.environ.get("ZEE_HANDS", ROOT.parent / "shared" / "hands"))
CORPUS_HANDS = ["schunk", "robotiq_2f_140", "robotiq_3f", "qbhand", "heri_II",
                "test_ee", "test_ee_spread", "two_finger", "two_finger_mimic"]

pytest_plugins = ("tiers", "pytester")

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


def hand_source(hand_id: str, name: str) -> str:
    """The services' ``HAND=URDF,SRDF`` argument: a corpus or ``bundled:`` hand served as ``hand_id``."""
    urdf, srdf = hand_files(name)
    return f"{hand_id}={urdf},{srdf}"


@contextmanager
def dummy_stack(hands: dict[str, str], log_dir: Path | None = None) -> Iterator[Stack]:
    """Extractor, commander and a hal_dummy for each hand (hand id -> corpus or ``bundled:`` name), each its
    own process on a free port, every hand ready. The extractor reads the run's cached catalogs
    (:func:`seeded_catalogs`), as it would its own from an earlier start."""
    with tempfile.TemporaryDirectory(prefix="zee-catalogs-") as catalogs, \
            Stack(bus.free_port(), log_dir=log_dir) as stack:
        sources = [hand_source(h, name) for h, name in hands.items()]
        stack.extractor(*sources, catalogs=seeded_catalogs(Path(catalogs), hands))
        stack.commander()
        for source in sources:
            stack.hal_dummy(source)
        for hand in hands:
            stack.wait_ready(hand, 60)
        yield stack


def wait_streamed(session: zenoh.Session, hand: str, timeout: float = 30.0) -> None:
    """Until the commander streams set-points to ``hand``: it has learnt of a new HAL (through its own presence
    watcher, after the HAL's token is up) and ticks it."""
    streamed = threading.Event()
    sub = session.declare_subscriber(bus.KeySpace().hand(hand).setpoint, lambda _sample: streamed.set())
    try:
        assert streamed.wait(timeout), f"the commander streamed no set-point to {hand} within {timeout} s"
    finally:
        sub.undeclare()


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


@pytest.fixture(scope="session", autouse=True)
def compiled_once(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The processes a test starts compile zee's modules once for the whole run, into a cache of the run
    (never beside the sources): with PYTHONDONTWRITEBYTECODE set, as in this project's Dockerfile, every one of
    the run's `python -m ...` processes compiled every module it imports again (0.05-0.2 s of CPU each)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("PYTHONDONTWRITEBYTECODE", raising=False)
        yield from _session_env(tmp_path_factory, "pycache", "PYTHONPYCACHEPREFIX")


@pytest.fixture(scope="session", autouse=True)
def interruptible_children() -> None:
    """Children of this test run get SIGINT's default action, however the run was started: a shell starts a
    background job (`.ci/run &`) with SIGINT ignored, every child would inherit that, and the Ctrl-C tests would
    see `zee view` ignore the interrupt. A handler (unlike SIG_IGN) is reset to the default by exec."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def no_inherited_user(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test starts presenting the default user: a $ZEE_USER from the developer's shell, or one a test
    left in this process's environment, would give every later client command another role (the commander's
    cannot send goals: each `zee grasp` then waited out its timeout)."""
    monkeypatch.delenv(credentials.ENV_USER, raising=False)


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
def reusable_port() -> int:
    """A free loopback port below the kernel's ephemeral range, for a test that closes its listener and binds the
    port again: in the ephemeral range, any listener on port 0 or outgoing connection of a parallel test may take
    it in between (the embedded-mesh test once found its seed port taken that way)."""
    ranges = Path("/proc/sys/net/ipv4/ip_local_port_range")
    low = int(ranges.read_text().split()[0]) if ranges.exists() else 32768
    rng = random.Random()
    for _ in range(1000):
        candidate = rng.randrange(max(1024, low - 12000), low)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", candidate))
            except OSError:
                continue
        return candidate
    raise RuntimeError("no free loopback port below the ephemeral range")


@pytest.fixture
def pair(port: int) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peers in this process on loopback: ``a`` listens on ``port``, ``b`` connects to it."""
    with (
        bus.open_session(bus.peer_config([bus.loopback(port)])) as a,
        bus.open_session(bus.peer_config(connect=[bus.loopback(port)])) as b,
    ):
        assert eventually(lambda: len(b.info.peers_zid()) == 1)
        yield a, b
