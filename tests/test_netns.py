"""Three hosts on one machine: Linux network namespaces joined by veth pairs, a router between them.

    root (this test) ──veth── A: router, extractor, commander ──veth── B: HAL "left"
                                                               └─veth── C: HAL "right"

Every address is private and lives only on links this test creates (10.231.x.y); the namespaces and
links are removed in `finally` blocks even when a step fails. Needs root and iproute2; skipped
otherwise. Taking B's link down is a host that drops off the network: its hand must vanish within
about one liveliness lease, its running goal must abort, C must not notice, and B must come back
by itself when the link does.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from schemas.messages import ErrorCode, GoalResult, GoalStatus, GraspGoal, HandState
from zee import bus, fleet
from zee.client import HandClient
from zee.hands import bundled
from zee.router import RouterProcess, client_env

pytestmark = [pytest.mark.process, pytest.mark.timeout(120)]

PORT = bus.DEFAULT_PORT  # each namespace has its own ports: the real default is free in A
HANDS = {"left": bundled()["five_finger"], "right": bundled()["three_finger"]}
FINGER = {"left": "index", "right": "finger_a"}
OK = (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)
SUFFIX = f"{os.getpid() % 100000}"  # namespace and root-side link names unique to this run
LEASE_S = bus.DEFAULT_LEASE_MS / 1000


def ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess[str]:
    cmd = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=10)


def netns_unavailable() -> str | None:
    """Why this machine cannot run the test, or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux-only"
    if os.geteuid() != 0:
        return "creating network namespaces and veth pairs needs root"
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    probe = f"zeeprobe{SUFFIX}"
    try:
        ip("netns", "add", probe)
    except subprocess.CalledProcessError as e:
        return f"`ip netns add` failed (no netns support here?): {e.stderr.strip()}"
    finally:
        ip("netns", "del", probe, check=False)
    routes = ip("-4", "route").stdout
    if "10.231." in routes:
        return "10.231.0.0/16 is already routed on this machine; refusing to shadow it"
    return None


@dataclass
class Hosts:
    """The namespaces, their links and every process started in them."""

    a: str = f"zee-a-{SUFFIX}"
    b: str = f"zee-b-{SUFFIX}"
    c: str = f"zee-c-{SUFFIX}"
    root_link: str = f"zee{SUFFIX}"  # root side of root<->A; the other names live inside namespaces
    a_from_root: str = "10.231.0.2"
    a_from_b: str = "10.231.1.1"
    a_from_c: str = "10.231.2.1"
    b_link: str = "eth-a"  # B's end of A<->B (each end is named after the host it leads to): the cable to pull
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list)
    log_dir: Path = Path(".")

    def create(self) -> None:
        for ns in (self.a, self.b, self.c):
            ip("netns", "add", ns)
            ip("link", "set", "lo", "up", ns=ns)
        ip("link", "add", self.root_link, "type", "veth", "peer", "name", "eth-root", "netns", self.a)
        ip("addr", "add", "10.231.0.1/30", "dev", self.root_link)
        ip("link", "set", self.root_link, "up")
        ip("addr", "add", f"{self.a_from_root}/30", "dev", "eth-root", ns=self.a)
        ip("link", "set", "eth-root", "up", ns=self.a)
        for host, subnet, a_end in ((self.b, 1, "eth-b"), (self.c, 2, "eth-c")):
            # Created inside A with the far end moved into B or C: no name ever exists in the root namespace.
            ip("link", "add", a_end, "type", "veth", "peer", "name", "eth-a", "netns", host, ns=self.a)
            ip("addr", "add", f"10.231.{subnet}.1/24", "dev", a_end, ns=self.a)
            ip("link", "set", a_end, "up", ns=self.a)
            ip("addr", "add", f"10.231.{subnet}.2/24", "dev", "eth-a", ns=host)
            ip("link", "set", "eth-a", "up", ns=host)

    def run(self, ns: str, name: str, module: str, *args: str, connect: str) -> subprocess.Popen[bytes]:
        out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - the child owns it
        # `ip netns exec` execs the command in place: the pid is the service's own, signals reach it.
        p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", module, *args],
                             env=client_env([connect]), stdout=out, stderr=out)
        out.close()
        self.processes.append(p)
        return p

    def destroy(self) -> None:
        for p in self.processes:
            if p.poll() is None:
                p.terminate()
        for p in self.processes:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        # Deleting a namespace deletes its veth ends, and a veth pair dies with either end.
        for ns in (self.a, self.b, self.c):
            ip("netns", "del", ns, check=False)
        ip("link", "del", self.root_link, check=False)


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hosts]:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    h = Hosts(log_dir=tmp_path_factory.mktemp("netns"))
    router = RouterProcess(PORT, host=h.a_from_root, listen_host="0.0.0.0", log_path=h.log_dir / "router.log",
                           prefix=["ip", "netns", "exec", h.a])
    try:
        h.create()
        router.start()
        local = f"tcp/127.0.0.1:{PORT}"
        h.run(h.a, "extractor", "services.extractor.service",
              *(f"{hand}={u},{s}" for hand, (u, s) in HANDS.items()), connect=local)
        h.run(h.a, "commander", "services.commander.service", connect=local)
        for ns, hand, via in ((h.b, "left", h.a_from_b), (h.c, "right", h.a_from_c)):
            urdf, srdf = HANDS[hand]
            h.run(ns, f"hal_{hand}", "services.hal_dummy.service", f"{hand}={urdf},{srdf}",
                  connect=f"tcp/{via}:{PORT}")
        yield h
    finally:
        router.__exit__()
        h.destroy()


@pytest.fixture(scope="module")
def session(hosts: Hosts) -> Iterator[zenoh.Session]:
    with bus.open_session(bus.client_config([f"tcp/{hosts.a_from_root}:{PORT}"])) as s:
        wait_alive(s, list(HANDS), 40)
        yield s


def wait_alive(session: zenoh.Session, hands: list[str], timeout: float) -> float:
    """Seconds until every hand has its HAL and commander alive (TimeoutError after ``timeout``)."""
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        alive = fleet.alive_services(session, timeout=1.0)
        if all({"hal", "commander"} <= alive.get(h, set()) for h in hands):
            return time.monotonic() - start
        time.sleep(0.05)
    raise TimeoutError(f"{hands} not alive after {timeout} s: {fleet.alive_services(session)}")


def grasp(session: zenoh.Session, hand: str, closure: float, *, settle_s: float = 0.0) -> GoalResult | None:
    """One trig goal. ``settle_s``: retry ``no_hal`` that long. A HAL that has just come back is alive
    a moment before its first state reaches the commander, which refuses goals until then."""
    deadline = time.monotonic() + settle_s
    with HandClient(session, hand) as client:
        while True:
            try:
                return client.grasp(GraspGoal("trig", [FINGER[hand]], closure=closure), timeout=30)
            except bus.RpcError as e:
                if e.code != ErrorCode.NO_HAL or time.monotonic() > deadline:
                    raise
                time.sleep(0.02)


class Gaps:
    """The longest silence between two states of a hand, as seen by this test's session."""

    def __init__(self, session: zenoh.Session, hand: str) -> None:
        self.longest = 0.0
        self._last: float | None = None
        self._sub = bus.TypedSubscriber(session, bus.KeySpace().hand(hand).state, HandState, self._on)

    def _on(self, _state: HandState, _sample: zenoh.Sample) -> None:
        now = time.monotonic()
        if self._last is not None:
            self.longest = max(self.longest, now - self._last)
        self._last = now

    def close(self) -> None:
        self._sub.close()


def test_goals_to_hands_on_two_hosts_succeed_through_the_router(hosts: Hosts, session: zenoh.Session) -> None:
    results: dict[str, GoalResult | None] = {}
    threads = [threading.Thread(target=lambda h=h: results.__setitem__(h, grasp(session, h, 70.0))) for h in HANDS]
    for t in threads:
        t.start()
    for t in threads:
        t.join(40)
    for hand in HANDS:
        result = results.get(hand)
        assert result is not None and result.status in OK, (hand, result)
    for hand in HANDS:
        grasp(session, hand, 0.0)
    rows = {r.hand: r for r in fleet.list_hands(session, window_s=0.5)}
    assert {h: rows[h].hal_kind for h in HANDS} == {"left": "dummy", "right": "dummy"}


def test_a_host_that_drops_off_loses_its_hand_and_comes_back(hosts: Hosts, session: zenoh.Session) -> None:
    changes: list[tuple[float, str, bool]] = []
    lost = threading.Event()
    back = threading.Event()

    def on_change(hand: str, alive: bool) -> None:
        changes.append((time.monotonic(), hand, alive))
        if hand == "left":
            (back if alive else lost).set()

    watcher = bus.PresenceWatcher(session, service="hal", on_change=on_change)
    right_gaps = Gaps(session, "right")
    try:
        assert watcher.wait("left") and watcher.wait("right")
        changes.clear()  # the history replay of both tokens is not a change
        lost.clear()
        back.clear()
        with HandClient(session, "left") as left:
            # A slow goal (several seconds), so it is still running when the host vanishes.
            goal = left.send(GraspGoal("trig", ["index"], closure=100.0, max_velocity=0.2))
            time.sleep(0.5)
            down_at = time.monotonic()
            ip("link", "set", hosts.b_link, "down", ns=hosts.b)
            try:
                assert lost.wait(4 * LEASE_S), "B's hand is still present"
                lost_after = next(t for t, h, a in changes if h == "left" and not a) - down_at
                result = left.wait(goal, 5)
                assert result is not None and result.status == GoalStatus.ABORTED and result.reason == "hal lost", \
                    result
                # C carries on while B is gone: its goals run, its states keep flowing.
                during = grasp(session, "right", 60.0)
                assert during is not None and during.status in OK, during
            finally:
                up_at = time.monotonic()
                ip("link", "set", hosts.b_link, "up", ns=hosts.b)
            assert back.wait(20), "B's hand did not come back"
            back_after = next(t for t, h, a in changes if h == "left" and a) - up_at
        wait_alive(session, ["left"], 10)
        again = grasp(session, "left", 60.0, settle_s=2.0)
        assert again is not None and again.status in OK, again
        assert grasp(session, "right", 0.0) is not None
        print(f"B link down -> left hand gone after {lost_after:.2f} s (lease {LEASE_S:g} s); "
              f"link up -> back after {back_after:.2f} s; longest gap in C's states {right_gaps.longest:.3f} s")
        assert lost_after < 2.5 * LEASE_S
        assert not [c for c in changes if c[1] == "right"], f"C's presence changed: {changes}"
        assert right_gaps.longest < 0.5
    finally:
        right_gaps.close()
        watcher.close()
