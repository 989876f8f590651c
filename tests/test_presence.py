"""Presence at fleet scale: 300 hands (tokens + hal/info from two processes, tests/fakehands.py).

A zenoh 1.10 liveliness query matching more than 256 tokens hangs past its timeout; `zee ls`, the
commander and the viewer follow liveliness by subscription instead, and must see every hand.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from zee import bus, fleet
from zee.stack import Stack

pytestmark = [pytest.mark.process, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[1]
PER_PROCESS = 150
GROUPS = ("fa", "fb")
HANDS = {f"{g}-{i}" for g in GROUPS for i in range(PER_PROCESS)}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def wait_tokens(stack: Stack, service: str, count: int, timeout: float) -> set[str]:
    assert stack.session is not None
    tokens = fleet._Tokens(stack.session, bus.KeySpace().all_hands(f"alive/{service}"))
    try:
        deadline = time.monotonic() + timeout
        while len(alive := tokens.settle(1.0)) < count and time.monotonic() < deadline:
            stack._check_alive()
        return alive
    finally:
        tokens.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with Stack(bus.free_port(), log_dir=tmp_path_factory.mktemp("presence")) as s:
        for group in GROUPS:
            s.add(f"fake-{group}", "tests.fakehands", [group, str(PER_PROCESS)])
        assert len(wait_tokens(s, "hal", len(HANDS), 60)) == len(HANDS)
        yield s


def test_ls_lists_300_hands_within_2_s(stack: Stack) -> None:
    assert stack.session is not None
    start = time.monotonic()
    rows = fleet.list_hands(stack.session, window_s=1.0)
    elapsed = time.monotonic() - start
    assert {r.hand for r in rows} == HANDS
    assert all(r.hal_kind == "fake" and r.services == ["hal"] for r in rows)
    print(f"list_hands: {len(rows)} hands in {elapsed:.2f} s (window 1 s)")
    assert elapsed < 2.0, elapsed
    # The command itself, against the start-up of a zee command that does nothing on the bus.
    env = {**os.environ, bus.ENV_CONNECT: bus.loopback(stack.port), bus.ENV_AUTH: "1"}
    start = time.monotonic()
    subprocess.run([sys.executable, "-m", "zee.fleet", "--help"], env=env, cwd=ROOT, capture_output=True, check=True)
    startup = time.monotonic() - start
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "zee.fleet", "ls", "--json"], env=env, cwd=ROOT,
                          capture_output=True, timeout=60)
    took = time.monotonic() - start
    assert done.returncode == 0, done.stderr
    assert {r["hand"] for r in json.loads(done.stdout)} == HANDS
    print(f"zee ls --json: {took:.2f} s, of which {startup:.2f} s interpreter and imports")
    assert took - startup < 2.5, (took, startup)  # the session's own opening comes on top of the 2 s


def test_the_viewer_sees_300_hands(stack: Stack) -> None:
    from zee.viewer import Viewer

    assert stack.session is not None
    viewer = Viewer(stack.session, [], port=bus.free_port())
    try:
        deadline = time.monotonic() + 10
        while {h for h, live in viewer.live.items() if live.alive} != HANDS:
            assert time.monotonic() < deadline, len([1 for live in viewer.live.values() if live.alive])
            time.sleep(0.1)
    finally:
        viewer.close()


def test_health_and_alive_services_past_256_tokens(stack: Stack) -> None:
    assert stack.session is not None
    start = time.monotonic()
    alive = fleet.alive_services(stack.session, timeout=2.0)
    assert set(alive) == HANDS and time.monotonic() - start < 2.0
    assert fleet.check_alive(stack.session, "hal", timeout=2.0) == sorted(HANDS)
    assert fleet.check_alive(stack.session, "hal", "fa-7", timeout=2.0) == ["fa-7"]
    assert fleet.check_alive(stack.session, "hal", "nobody", timeout=0.5) == []


def test_the_commander_serves_300_hands_with_bounded_memory_per_hand(stack: Stack) -> None:
    commander = stack.commander()
    assert commander.process is not None
    time.sleep(3.0)  # imported and subscribed, every HAL token seen: no hand described yet
    base = rss_mb(commander.process.pid)
    described = [stack.add(f"described-{g}", "tests.fakehands", [f"d{g}", str(PER_PROCESS), "--described"])
                 for g in GROUPS]
    try:
        ready = wait_tokens(stack, "commander", 2 * PER_PROCESS, 120)
        assert len({h for h in ready if h.split("/")[1].startswith("d")}) == 2 * PER_PROCESS
        time.sleep(2.0)
        per_hand = (rss_mb(commander.process.pid) - base) / (2 * PER_PROCESS)
        print(f"commander: {base:.0f} MB with no hand, {per_hand * 1e3:.0f} kB per described hand")
        assert per_hand < 1.0, per_hand
    finally:
        for service in described:
            stack.stop(service.name)
        stack.stop(commander.name)
