"""Presence: liveliness tokens a process holds while it runs, and who holds them."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import zenoh

from zee.keys import KeySpace, validate_chunk

log = logging.getLogger("zee.bus")


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token (e.g. ``keys.alive("hal")``); it vanishes when the process dies."""
    return session.liveliness().declare_token(key)


class PresenceWatcher:
    """Which hands have a given service alive (default: the HAL), from liveliness tokens.

    ``space`` defaults to :meth:`KeySpace.from_env`, like every zee service.
    Liveliness history means hands that were alive before the watcher started are reported too.
    ``on_change(hand, alive)`` runs on a Zenoh thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        space: KeySpace | None = None,
        service: str = "hal",
        on_change: Callable[[str, bool], None] | None = None,
    ) -> None:
        self.space = space or KeySpace.from_env()
        self.service = validate_chunk(service, "service name")
        self._on_change = on_change
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            self.space.all_alive(self.service), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parts = self.space.split(str(sample.key_expr))
        if parts is None:
            return
        hand = parts[0]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            changed = (hand in self._alive) != alive
            (self._alive.add if alive else self._alive.discard)(hand)
            self._cond.notify_all()
        if changed and self._on_change is not None:
            try:
                self._on_change(hand, alive)
            except Exception:
                log.exception("presence callback failed")

    @property
    def hands(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    def is_alive(self, hand: str) -> bool:
        with self._cond:
            return hand in self._alive

    def wait(self, hand: str, alive: bool = True, timeout: float = 2.0) -> bool:
        """Block until ``hand`` is (or is not) alive; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: (hand in self._alive) == alive, timeout)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> PresenceWatcher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
