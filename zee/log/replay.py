"""``zee replay``: a log republished on Zenoh with its recorded pacing, at any speed, some keys only."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from mcap.exceptions import McapError

from zee import bus
from zee.keys import LIVELINESS_CHUNK
from zee.log.files import log_files
from zee.log.layout import RAW_ENCODING
from zee.log.reader import FileReport, LogMessage, decode, iter_log
from zee.log.schema import LATCHED_TYPES, STAMP_TYPES


@dataclass
class ReplayStats:
    published: int = 0
    skipped: int = 0  # filtered out, liveliness, or garbage without include_garbage
    duration_s: float = 0.0
    max_lag_ms: float = 0.0  # how late the worst message went out against its schedule
    per_key: dict[str, int] = field(default_factory=dict)


_STAMPED = frozenset(t.__name__ for t in STAMP_TYPES)
_LATCHED = frozenset(t.__name__ for t in LATCHED_TYPES)


class _Outlets:
    """One publisher per key, declared on first use (latched keys through a cached publisher)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._pubs: dict[tuple[str, str], Any] = {}

    def put(self, key: str, data: bytes, encoding: zenoh.Encoding, latched: bool) -> None:
        pub = self._pubs.get((key, str(encoding)))
        if pub is None:
            if latched:
                pub = bus.declare_latched_publisher(self.session, key)
            else:
                # Replay is not a control loop: never drop (a test or a debugging session counts on it).
                pub = self.session.declare_publisher(key, encoding=encoding,
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[(key, str(encoding))] = pub
        pub.put(data)

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


def _wire(m: LogMessage, restamp_ns: int | None) -> tuple[bytes, zenoh.Encoding]:
    """The bytes to publish: zee messages go back as msgpack (the bus format), others as stored."""
    if m.garbage or m.encoding == RAW_ENCODING:
        return m.data, zenoh.Encoding.APPLICATION_OCTET_STREAM
    if not m.type_name:
        return m.data, (bus.JSON if m.encoding == "json" else bus.MSGPACK)
    if m.encoding == "msgpack" and restamp_ns is None:
        return m.data, bus.MSGPACK
    msg = decode(m)
    if restamp_ns is not None and m.type_name in _STAMPED:
        msg = msgspec.structs.replace(msg, stamp_ns=msg.stamp_ns + restamp_ns)
    return bus.encode_payload(msg)[0], bus.MSGPACK


REPLAY_PREFIX = "replay"  # zee replay publishes under this prefix unless --live


def recorded_hands(paths: Iterable[str | Path], keys: Sequence[str] | None = None) -> dict[str, set[str]]:
    """Key base -> the hands whose keys the log holds (inside ``keys``, if given), from each file's summary when it
    has one (no message read), else from its records."""
    from mcap.reader import make_reader

    patterns = [zenoh.KeyExpr(k) for k in keys or ()]
    out: dict[str, set[str]] = {}
    for path in log_files(paths):
        topics: set[str] = set()
        base = "zee"
        try:
            with open(path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                meta = next((m.metadata for m in reader.iter_metadata() if m.name == "zee"), {})
            if summary is None:
                raise McapError("no summary")
            topics = {c.metadata.get("zee.key", c.topic) for c in summary.channels.values()}
            base = meta.get("key_base", base)
        except Exception:  # unfinished: read it through
            reports: list[FileReport] = []
            topics = {m.key for m in iter_log([path], reports=reports)}
            base = reports[0].metadata.get("key_base", base) if reports else base
        space = _space_of(base)
        for key in topics:
            parts = space.split(key)
            if parts is None or parts[0].startswith("@") or (patterns and not any(p.includes(key) for p in patterns)):
                continue
            out.setdefault(space.base, set()).add(parts[0])
    return out


def _space_of(base: str) -> bus.KeySpace:
    return bus.KeySpace.from_base(base)


def live_hands(session: zenoh.Session, hands: dict[str, set[str]], timeout: float = 2.0) -> list[str]:
    """The keys of the HALs alive now among ``hands`` (key base -> hands), e.g. ``zee/h1/alive/hal``."""
    from zee.fleet import check_alive

    alive: list[str] = []
    for base, names in sorted(hands.items()):
        space = _space_of(base)
        alive += [space.hand(h).alive("hal") for h in check_alive(session, "hal", space=space, timeout=timeout)
                  if h in names]
    return alive


def replay(
    session: zenoh.Session,
    paths: Iterable[str | Path],
    *,
    speed: float = 1.0,
    keys: Sequence[str] | None = None,
    include_garbage: bool = False,
    restamp: bool = False,
    stop: threading.Event | None = None,
    prefix: str | None = None,
) -> ReplayStats:
    """Republish a log on its original keys with the original pacing divided by ``speed``.

    ``prefix`` publishes every key under ``<prefix>/`` instead (``replay/zee/h1/state``), out of
    the live key space: what ``zee replay`` does unless told ``--live``.

    ``speed`` <= 0 or inf publishes as fast as possible. ``keys``: only keys inside these key
    expressions (``zee/*/state``, ``zee/h1/**``). Garbage is republished raw only with
    ``include_garbage``; liveliness is never faked. ``restamp`` shifts every ``stamp_ns`` by the
    time between recording and replay, so receivers see current stamps. Pacing follows the
    recorded receive times (``log_time``), in recorded order.
    """
    fast = not (0 < speed < math.inf)
    patterns = [zenoh.KeyExpr(k) for k in keys or ()]
    verdict: dict[str, bool] = {}
    outlets = _Outlets(session)
    stats = ReplayStats()
    first_log: int | None = None
    wall0 = time.monotonic()
    shift: int | None = None
    try:
        for m in iter_log(paths):
            if stop is not None and stop.is_set():
                break
            key = m.key
            if LIVELINESS_CHUNK in m.topic.split("/") or (m.garbage and not include_garbage):
                stats.skipped += 1
                continue
            ok = verdict.get(key)
            if ok is None:
                ok = verdict[key] = not patterns or any(p.includes(key) for p in patterns)
            if not ok:
                stats.skipped += 1
                continue
            if first_log is None:
                first_log, wall0 = m.log_time, time.monotonic()
                shift = time.time_ns() - m.log_time if restamp else None
            if not fast:
                due = wall0 + (m.log_time - first_log) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    stats.max_lag_ms = max(stats.max_lag_ms, -delay * 1e3)
            data, encoding = _wire(m, shift)
            outlets.put(f"{prefix}/{key}" if prefix else key, data, encoding, m.type_name in _LATCHED)
            stats.published += 1
            stats.per_key[key] = stats.per_key.get(key, 0) + 1
    finally:
        outlets.close()
    stats.duration_s = time.monotonic() - wall0 if first_log is not None else 0.0
    return stats
