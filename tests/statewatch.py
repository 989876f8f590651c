"""A hand's ``<hand>/state`` stream as a test sees it on Zenoh: the latest state, how many came, the fault codes
seen, and waits that wake on each state (no polling)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import zenoh

from schemas.messages import Fault, HandState
from zee import bus


class StateWatch:
    def __init__(self, session: zenoh.Session, hand: str) -> None:
        self.cond = threading.Condition()
        self.latest: HandState | None = None
        self.count = 0
        self.seen: dict[str, Fault] = {}  # every fault code published since the start (or the last clear), last one
        self.first_seen: dict[str, float] = {}  # fault code -> monotonic time it first came
        self._sub = bus.TypedSubscriber(session, bus.KeySpace().hand(hand).state, HandState, self._on)

    def _on(self, state: HandState, _sample: zenoh.Sample) -> None:
        with self.cond:
            self.latest, self.count = state, self.count + 1
            for f in state.faults:
                self.seen[f.code] = f
                self.first_seen.setdefault(f.code, time.monotonic())
            self.observe(state)
            self.cond.notify_all()

    def forget_faults(self) -> None:
        """From here on, ``seen`` and ``first_seen`` hold only what comes next."""
        with self.cond:
            self.seen.clear()
            self.first_seen.clear()

    def observe(self, state: HandState) -> None:
        """Called with each state, under the lock: a test's own bookkeeping."""

    def wait(self, predicate: Callable[[HandState], bool], timeout: float, what: str = "condition") -> HandState:
        """The first state (the latest one, or one to come) for which ``predicate`` holds."""
        with self.cond:
            ok = self.cond.wait_for(lambda: self.latest is not None and predicate(self.latest), timeout)
            assert ok, f"{what} not within {timeout} s; last state {self.latest}"
            assert self.latest is not None
            return self.latest

    def fresh(self, timeout: float, states: int = 1) -> HandState:
        """A state published after this call (``states`` of them): what the hand does now, not before."""
        with self.cond:
            after = self.count + states
        return self.wait(lambda _s: self.count >= after, timeout, f"{states} new state(s)")

    def reach(self, targets: dict[str, float], timeout: float, tolerance: float = 0.02) -> dict[str, float]:
        """Positions once every joint of ``targets`` is within ``tolerance`` of its value."""
        def reached(state: HandState) -> bool:
            now = positions(state)
            return all(abs(now.get(j, math.inf) - v) <= tolerance for j, v in targets.items())

        return positions(self.wait(reached, timeout, f"positions {targets}"))

    def positions(self) -> dict[str, float]:
        """The latest positions by joint name ({} before the first state)."""
        with self.cond:
            return {} if self.latest is None else positions(self.latest)

    def close(self) -> None:
        self._sub.close()

    def __enter__(self) -> StateWatch:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def positions(state: HandState) -> dict[str, float]:
    return dict(zip(state.names, state.position, strict=True))
