"""Liveliness lease under CPU load: spurious losses over a long run, and how fast a real loss is seen.

    python bench/lease.py --lease-ms 1000 --seconds 300 --hogs 8

A HAL-like process (a liveliness token and a 500 Hz state stream, as ``zee.hal`` sends them) and a
watcher (a liveliness subscriber, as the commander's ``PresenceWatcher``) run with the given lease, next
to ``--hogs`` busy processes. ``--topology router`` (the default) is `zee up`'s: the watcher's session is
the seed, a router, and the HAL its client (the commander is another client: what it sees of the HAL is
what the router sees); ``peer`` is the standalone services' mesh of peers. Every loss of the token the
watcher sees while the HAL process lives is spurious. Then the HAL process is frozen (SIGSTOP, a hung
host: only the lease can tell) and, restarted, killed (SIGKILL: its sockets close at once), each
``--trials`` times, timing the watcher's loss. The load average is sampled throughout. Last line: one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

import zenoh

from schemas.messages import HandState
from zee import bus

KEY = "bench/lease/alive/hal"
STATE = "bench/lease/state"


def hal_process(port: int, lease_ms: int, topology: str) -> None:
    config = (bus.client_config([bus.loopback(port)], lease_ms=lease_ms) if topology == "router" else
              bus.peer_config([bus.loopback(0)], [bus.loopback(port)], lease_ms=lease_ms))
    with bus.open_session(config) as s:
        token = bus.declare_alive(s, KEY)
        pub = bus.MsgPublisher(s, STATE, express=True)
        print("READY", flush=True)
        seq, period, deadline = 0, 0.002, time.monotonic()
        try:
            while True:
                pub.put(HandState(hand="lease", seq=seq, stamp_ns=time.time_ns(), names=["j"], position=[0.0]))
                seq += 1
                deadline += period
                delay = deadline - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -period:
                    deadline = time.monotonic()
        finally:
            token.undeclare()


def hog() -> None:
    while True:
        pass


class Watcher:
    def __init__(self, session: zenoh.Session) -> None:
        self.alive = threading.Event()
        self.lost_at: list[float] = []
        self._sub = session.liveliness().declare_subscriber(KEY, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.set()
        else:
            self.alive.clear()
            self.lost_at.append(time.monotonic())


def start_hal(port: int, lease_ms: int, topology: str) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, __file__, "--child", "hal", str(port), str(lease_ms), topology],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "READY"
    return p


def detection(port: int, lease_ms: int, topology: str, watcher: Watcher, sig: signal.Signals) -> float:
    p = start_hal(port, lease_ms, topology)
    try:
        if not watcher.alive.wait(10):
            raise RuntimeError("the HAL's token never appeared")
        time.sleep(0.5)
        n = len(watcher.lost_at)
        at = time.monotonic()
        p.send_signal(sig)
        deadline = at + 10 * lease_ms / 1000
        while len(watcher.lost_at) == n and time.monotonic() < deadline:
            time.sleep(0.001)
        return (watcher.lost_at[n] - at) if len(watcher.lost_at) > n else float("inf")
    finally:
        p.kill()
        p.wait(10)
        time.sleep(0.3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lease-ms", type=int, default=bus.DEFAULT_LEASE_MS)
    parser.add_argument("--seconds", type=float, default=300.0, help="length of the run under load")
    parser.add_argument("--hogs", type=int, default=8, help="busy processes next to it")
    parser.add_argument("--trials", type=int, default=5, help="frozen and killed HALs timed, each")
    parser.add_argument("--topology", choices=("router", "peer"), default="router",
                        help="the HAL a client of the watcher's router (as in `zee up`), or peers")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        if args.child[0] == "hog":
            hog()
        hal_process(int(args.child[1]), int(args.child[2]), args.child[3])
        return 0
    port = bus.free_port()
    hogs = [subprocess.Popen([sys.executable, __file__, "--child", "hog"]) for _ in range(args.hogs)]
    loads: list[float] = []
    try:
        make = bus.router_config if args.topology == "router" else bus.peer_config
        with bus.open_session(make([bus.loopback(port)], lease_ms=args.lease_ms)) as session:
            watcher = Watcher(session)
            hal = start_hal(port, args.lease_ms, args.topology)
            if not watcher.alive.wait(10):
                raise RuntimeError("the HAL's token never appeared")
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                time.sleep(min(5.0, max(end - time.monotonic(), 0.0)))
                loads.append(os.getloadavg()[0])
            assert hal.poll() is None, "the HAL process died"
            spurious = len(watcher.lost_at)
            hal.kill()
            hal.wait(10)
            time.sleep(0.5)
            where = (port, args.lease_ms, args.topology, watcher)
            frozen = [detection(*where, signal.SIGSTOP) for _ in range(args.trials)]
            killed = [detection(*where, signal.SIGKILL) for _ in range(args.trials)]
    finally:
        for h in hogs:
            h.kill()
        for h in hogs:
            h.wait(10)
    print(json.dumps({
        "lease_ms": args.lease_ms, "topology": args.topology, "seconds": args.seconds, "hogs": args.hogs,
        "load_min": round(min(loads), 1), "load_mean": round(sum(loads) / len(loads), 1),
        "spurious_losses": spurious,
        "frozen_detect_s": {"max": round(max(frozen), 3), "mean": round(sum(frozen) / len(frozen), 3)},
        "killed_detect_s": {"max": round(max(killed), 3), "mean": round(sum(killed) / len(killed), 3)},
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
