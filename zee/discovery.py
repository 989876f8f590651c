"""Waiting for what a command needs before it asks.

A session that has just opened learns where the mesh's queryables and tokens are within milliseconds,
but a query sent before that finds nothing ("nothing serves ..."), and a liveliness query says "not
alive". So a client first waits, bounded by its timeout, for the service's liveliness token and for
Zenoh's matching status of a querier on the key it will query; when it gives up it says what it
waited for and where it looked.
"""

from __future__ import annotations

import threading
import time

import zenoh

from zee.errors import Unreachable

__all__ = ["Unreachable", "need", "settle", "wait_alive", "wait_served"]

POLL_S = 0.005


def wait_alive(session: zenoh.Session, key: str, timeout: float) -> bool:
    """True as soon as a liveliness token on ``key`` (a key or a pattern) is known; False after ``timeout``."""
    seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    subscriber = session.liveliness().declare_subscriber(key, on_sample, history=True)
    try:
        return seen.wait(max(timeout, 0.0))
    finally:
        subscriber.undeclare()


def wait_served(session: zenoh.Session, key: str, timeout: float) -> bool:
    """True as soon as some queryable matches ``key`` (Zenoh's querier matching status); False after ``timeout``."""
    querier = session.declare_querier(key)
    try:
        deadline = time.monotonic() + timeout
        while not querier.matching_status.matching:  # type: ignore[attr-defined]  # a MatchingStatus; the stub says bool
            if time.monotonic() >= deadline:
                return False
            time.sleep(POLL_S)
        return True
    finally:
        querier.undeclare()


def need(session: zenoh.Session, what: str, timeout: float, where: str, *, alive: str | None = None,
         served: str | None = None) -> float:
    """Wait for the token ``alive`` and the queryable ``served`` (either may be None) within ``timeout``.

    Returns the time left; raises :class:`Unreachable` naming ``what`` ("commander for five_finger")
    and ``where`` ("endpoint tcp/127.0.0.1:7447") when they did not appear in time.
    """
    deadline = time.monotonic() + timeout
    ok = alive is None or wait_alive(session, alive, timeout)
    ok = ok and (served is None or wait_served(session, served, deadline - time.monotonic()))
    if not ok:
        raise Unreachable(f"no {what} after {timeout:.1f} s — is `zee up` running? {where}")
    return max(deadline - time.monotonic(), 0.0)


def settle(session: zenoh.Session, quiet_s: float = 0.3, timeout: float = 2.0) -> None:
    """Wait until the set of peers and routers this session is linked to stopped changing for ``quiet_s``
    (gossip introduces the mesh's peers one by one), at most ``timeout``: after that, what the session
    does not know of is most likely not there."""
    deadline = time.monotonic() + timeout
    last: frozenset[str] = frozenset()
    changed = time.monotonic()
    while time.monotonic() < deadline:
        now = frozenset(str(z) for z in (*session.info.peers_zid(), *session.info.routers_zid()))
        if now != last:
            last, changed = now, time.monotonic()
        elif time.monotonic() - changed >= quiet_s:
            return
        time.sleep(POLL_S * 4)
