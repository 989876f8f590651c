"""A fleet on loopback: a `zee.router` process and every service as a Zenoh client of it.

Two hands on two dummy HALs share one key space through the router; `zee ls` sees both; a router
that is killed and started again on the same port is rejoined by every service on its own.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from schemas.messages import ErrorCode, GoalResult, GoalStatus, GraspGoal
from zee import bus, fleet
from zee.client import HandClient
from zee.hands import bundled
from zee.router import RouterProcess, client_env

pytestmark = [pytest.mark.process, pytest.mark.timeout(90)]

HANDS = {"left": bundled()["five_finger"], "right": bundled()["three_finger"]}
FINGER = {"left": "index", "right": "finger_a"}
OK = (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)


def source(hand: str) -> str:
    urdf, srdf = HANDS[hand]
    return f"{hand}={urdf},{srdf}"


class Fleet:
    """The router and the services (client mode), each its own process, logs in `log_dir`."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.router = RouterProcess(bus.free_port(), log_path=log_dir / "router.log")
        self.services: dict[str, subprocess.Popen[bytes]] = {}

    def start_service(self, name: str, module: str, *args: str) -> None:
        out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - the child owns it
        self.services[name] = subprocess.Popen([sys.executable, "-m", module, *args],
                                               env=client_env([self.router.endpoint]), stdout=out, stderr=out)
        out.close()

    def check(self) -> None:
        for name, p in self.services.items():
            assert p.poll() is None, f"{name} exited with {p.returncode}: see {self.log_dir / (name + '.log')}"

    def stop(self) -> None:
        for p in self.services.values():
            if p.poll() is None:
                p.terminate()
        for p in self.services.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.router.__exit__()


def wait_ready(session: zenoh.Session, hands: list[str], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = fleet.alive_services(session, timeout=1.0)
        if all({"hal", "commander"} <= alive.get(h, set()) for h in hands):
            return
        time.sleep(0.1)
    raise TimeoutError(f"{hands} not ready after {timeout} s: {fleet.alive_services(session)}")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    f = Fleet(tmp_path_factory.mktemp("fleet"))
    f.router.start()
    try:
        f.start_service("extractor", "services.extractor.service", *(source(h) for h in HANDS))
        f.start_service("commander", "services.commander.service")
        for hand in HANDS:
            f.start_service(f"hal_{hand}", "services.hal_dummy.service", source(hand))
        yield f
    finally:
        f.stop()


@pytest.fixture(scope="module")
def session(cluster: Fleet) -> Iterator[zenoh.Session]:
    with bus.open_session(bus.client_config([cluster.router.endpoint])) as s:
        wait_ready(s, list(HANDS), 40)
        yield s


def grasp_all(session: zenoh.Session, closure: float, settle_s: float = 0.0) -> dict[str, GoalResult | None]:
    """One goal per hand, sent together so both hands move at the same time.

    ``settle_s``: retry ``no_hal`` that long. A HAL that has just come back is alive a moment before
    its first state reaches the commander, which refuses goals until then.
    """
    results: dict[str, GoalResult | None] = {}

    def one(hand: str) -> None:
        deadline = time.monotonic() + settle_s
        with HandClient(session, hand) as client:
            while True:
                try:
                    results[hand] = client.grasp(GraspGoal("trig", [FINGER[hand]], closure=closure), timeout=20)
                    return
                except bus.RpcError as e:
                    if e.code != ErrorCode.NO_HAL or time.monotonic() > deadline:
                        raise
                    time.sleep(0.02)

    threads = [threading.Thread(target=one, args=(h,)) for h in HANDS]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    return results


def test_goals_to_two_hands_on_two_hals_succeed_through_the_router(cluster: Fleet, session: zenoh.Session) -> None:
    # Every service is a client: nothing here is peer-to-peer, all of it crosses the router.
    results = grasp_all(session, 80.0)
    for hand in HANDS:
        result = results.get(hand)
        assert result is not None and result.status in OK, (hand, result)
    grasp_all(session, 0.0)
    cluster.check()


def test_ls_lists_both_hands_with_kind_rate_and_catalog(cluster: Fleet, session: zenoh.Session) -> None:
    # What this process receives meanwhile, counted by a subscriber of its own: a loaded host delivers fewer
    # states, and `ls` must report what arrives, whatever that is.
    received: dict[str, list[int]] = {hand: [] for hand in HANDS}
    counters = [session.declare_subscriber(bus.KeySpace().hand(hand).state,
                                           lambda _s, at=received[hand]: at.append(time.monotonic_ns()))
                for hand in HANDS]
    try:
        rows = {r.hand: r for r in fleet.list_hands(session, window_s=1.0)}
    finally:
        for counter in counters:
            counter.undeclare()
    assert set(rows) == set(HANDS)
    for hand, row in rows.items():
        with HandClient(session, hand) as client:
            catalog_size = len(client.actions().actions)
        assert row.hal_kind == "dummy"
        assert row.hal_rate_hz == 500.0
        # 500 Hz measured at the receiver, through the router, with six processes on two cores.
        stamps = received[hand]
        arriving = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        assert row.state_rate_hz is not None and row.state_rate_hz <= 600, row
        assert abs(row.state_rate_hz - arriving) < 0.2 * arriving + 20, (row, arriving)
        assert row.state_age_s is not None and 0 <= row.state_age_s < 0.5, row
        assert row.catalog_actions == catalog_size > 0
        assert row.commander
        assert set(row.services) == {"hal", "commander", "extractor"}
    assert rows["left"].joints == 13 and rows["right"].joints == 7


def test_ls_and_health_commands(cluster: Fleet) -> None:
    base = [sys.executable, "-m", "zee.fleet"]
    connect = ["--connect", cluster.router.endpoint]
    ls = subprocess.run([*base, "ls", "--json", "--window", "0.5", *connect], capture_output=True, timeout=30)
    assert ls.returncode == 0, ls.stderr
    assert b"no other zee process" not in ls.stderr
    rows = json.loads(ls.stdout)
    assert [(r["hand"], r["hal_kind"], r["commander"]) for r in rows] == [("left", "dummy", True),
                                                                          ("right", "dummy", True)]
    healthy = subprocess.run([*base, "health", "--service", "hal", "--hand", "left", *connect], timeout=30)
    missing = subprocess.run([*base, "health", "--service", "hal", "--hand", "nobody", *connect], timeout=30)
    assert (healthy.returncode, missing.returncode) == (0, 1)


def test_ls_says_when_it_found_nobody_to_ask() -> None:
    with socket.socket() as squatter:  # the mesh's port held by a program that is not zee
        squatter.bind((bus.LOCALHOST, 0))
        squatter.listen()
        port = squatter.getsockname()[1]
        session_env = (bus.ENV_CONFIG, bus.ENV_MODE, bus.ENV_CONNECT, bus.ENV_LISTEN)
        env = {k: v for k, v in os.environ.items() if k not in session_env}  # the embedded mesh
        ls = subprocess.run([sys.executable, "-m", "zee.fleet", "ls", "--window", "0.3", "--port", str(port)],
                            capture_output=True, text=True, env=env, timeout=60)
    assert ls.returncode == 0, ls.stderr
    assert "0 hands alive" in ls.stdout
    assert f"zee ls: no other zee process linked at endpoint {bus.loopback(port)}: is `zee up` running?" in ls.stderr


def test_router_restart_services_reconnect_by_themselves(cluster: Fleet, session: zenoh.Session) -> None:
    cluster.router.kill()
    # The router was the only path between the services: presence must go, not linger.
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and fleet.alive_services(session, timeout=0.5):
        time.sleep(0.1)
    assert not fleet.alive_services(session, timeout=0.5)
    restarted = time.monotonic()
    cluster.router.start()
    wait_ready(session, list(HANDS), 30)
    rejoined = time.monotonic() - restarted
    results = grasp_all(session, 60.0, settle_s=2.0)
    recovered = time.monotonic() - restarted
    print(f"router restart: services alive again after {rejoined:.2f} s, goals done after {recovered:.2f} s")
    for hand in HANDS:
        result = results.get(hand)
        assert result is not None and result.status in OK, (hand, result)
    cluster.check()
    log = (cluster.log_dir / "router.log").read_text()
    assert log.count("listening on") == 2 and "connected" in log
