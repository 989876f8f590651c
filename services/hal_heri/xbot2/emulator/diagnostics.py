"""What the emulated server notes about the commands it receives (spec §5.5 step 3): the last header,
per-session sequence gaps and inter-command times, and complaints logged without flooding."""

from __future__ import annotations

import collections
import logging
import math
import statistics
import time
from dataclasses import dataclass, field
from typing import Final

from ..command import CommandHeader
from ..layout import SEQ_MASK

log = logging.getLogger("xbot2_emulator")

_STATS_WINDOW: Final = 100  # §5.5 step 3: inter-packet statistics over 100 samples
_OUTLIER_SIGMAS: Final = 5.0
_MAX_SESSIONS: Final = 64  # per-session statistics kept; oldest dropped first


class RateLimitedLog:
    """Logs each kind of complaint at most once per interval, so a flood of bad input cannot
    flood stderr or slow the cycle down; suppressed repeats are counted in the next line."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def __call__(self, level: int, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self._interval:
            self._suppressed[key] += 1
            return
        self._last[key] = now
        repeats = self._suppressed.pop(key, 0)
        suffix = f" (+{repeats} similar suppressed)" if repeats else ""
        log.log(level, msg + suffix, *args)


@dataclass
class _SessionStats:
    last_seq: int
    last_recv_ns: int
    intervals: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=_STATS_WINDOW))
    delays: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=_STATS_WINDOW))
    missed: int = 0


class CommandStats:
    """The header of the last command and each client session's statistics (names follow the V3a
    ``cmd_stats`` service)."""

    def __init__(self, complain: RateLimitedLog) -> None:
        self.last_seq = 0  # AMBIGUOUS: spec gives no "never" value; zero like a fresh C++ member
        self.last_session_id = 0
        self.last_recv_ns: int | None = None
        self.sessions: dict[int, _SessionStats] = {}
        self._complain = complain

    def record(self, head: CommandHeader, now: float, *, streaming: bool) -> None:
        """Note one command header received at ``now`` (monotonic s); ``streaming`` while commands are
        being applied in a row, else this session's statistics restart from this seq."""
        now_ns = int(now * 1e9)
        self.last_seq = head.seq
        self.last_session_id = head.client_session_id
        self.last_recv_ns = now_ns
        stats = self.sessions.get(head.client_session_id)
        if not streaming or stats is None:
            self.sessions.pop(head.client_session_id, None)
            self.sessions[head.client_session_id] = _SessionStats(head.seq, now_ns)
            if len(self.sessions) > _MAX_SESSIONS:  # garbage headers carry random session ids
                del self.sessions[next(iter(self.sessions))]
            return
        gap = (head.seq - stats.last_seq) & SEQ_MASK
        if gap > 1:
            stats.missed += gap - 1
            self._complain(
                logging.WARNING, "missed", "session %x: %d command(s) missed", head.client_session_id, gap - 1
            )
        interval = (now_ns - stats.last_recv_ns) * 1e-9
        # Transport delay is only meaningful when client and server share CLOCK_MONOTONIC (§5.2).
        delay = (now_ns - head.stamp_ns) * 1e-9
        if len(stats.intervals) >= 10:
            mean = statistics.fmean(stats.intervals)
            # Floor sigma at 1 ms: intake is quantised to the cycle, so a steady stream has
            # near-zero spread and one-cycle jitter would otherwise count as an outlier.
            sigma = max(statistics.pstdev(stats.intervals), 1e-3)
            if abs(interval - mean) > _OUTLIER_SIGMAS * sigma:
                self._complain(
                    logging.WARNING,
                    "interval",
                    "session %x: inter-command time %.4f s is an outlier (mean %.4f s)",
                    head.client_session_id,
                    interval,
                    mean,
                )
        stats.intervals.append(interval)
        stats.delays.append(delay)
        stats.last_seq = head.seq
        stats.last_recv_ns = now_ns
