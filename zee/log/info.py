"""``zee log info``: channels, counts, rates, time span, ``seq`` gaps and latency per key."""

from __future__ import annotations

import math
import re
from array import array
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from zee.log.reader import FileReport, LogMessage, decode, iter_log


@dataclass
class ChannelInfo:
    topic: str
    type_name: str
    encoding: str
    garbage: bool = False
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    has_seq: bool = False
    gaps: int = 0  # places where seq jumped forward by more than one
    missing: int = 0  # messages those jumps skipped
    restarts: int = 0  # seq went backwards (publisher restarted, or reordering)
    first_gaps: list[tuple[int, int, int]] = field(default_factory=list)  # (log time, last seq, next seq)
    latency_ms: dict[str, float] = field(default_factory=dict)  # p50 / p99 / max of log_time - publish_time

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else math.nan


_GOAL_TOPIC = re.compile(r"(?P<base>.+)/goal/(?P<id>[^/]+)/(?P<what>request|feedback|result)(?P<garbage>/@garbage)?")


@dataclass
class GoalsInfo:
    """The goals of one hand (``topic`` ``<base>/<hand>/goal/*``): the many per-goal channels, summed up."""

    topic: str
    goals: int = 0  # distinct goal ids
    requests: int = 0
    feedback: int = 0
    results: int = 0
    garbage: int = 0
    statuses: dict[str, int] = field(default_factory=dict)  # result status -> count
    first_ns: int = 0
    last_ns: int = 0

    @property
    def count(self) -> int:
        return self.requests + self.feedback + self.results + self.garbage


@dataclass
class LogInfo:
    files: list[FileReport]
    channels: dict[str, ChannelInfo]
    messages: int = 0
    start_ns: int = 0
    end_ns: int = 0
    goals: dict[str, GoalsInfo] = field(default_factory=dict)  # by <base>/<hand>/goal/*

    @property
    def truncated(self) -> bool:
        return any(f.truncated for f in self.files)

    @property
    def garbage(self) -> int:
        return sum(c.count for c in self.channels.values() if c.garbage)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for f in out["files"]:
            f["path"] = str(f["path"])
            f["truncated"] = not f["complete"]
        for name, c in self.channels.items():
            out["channels"][name]["rate_hz"] = None if math.isnan(c.rate_hz) else round(c.rate_hz, 3)
        for topic, g in self.goals.items():
            out["goals"][topic]["count"] = g.count
        out.update(truncated=self.truncated, garbage=self.garbage, duration_s=self.duration_s)
        return out


def _percentiles(values: array[int]) -> dict[str, float]:
    if not values:
        return {}
    import numpy as np

    a = np.frombuffer(values, dtype=np.int64) / 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def log_info(paths: Iterable[str | Path]) -> LogInfo:
    """Channels, counts, rates, time span, seq gaps per key and latency, over every file given."""
    reports: list[FileReport] = []
    channels: dict[str, ChannelInfo] = {}
    last_seq: dict[str, int] = {}
    latencies: dict[str, array[int]] = {}
    info = LogInfo(reports, channels)
    goal_ids: set[tuple[str, str]] = set()
    for m in iter_log(paths, reports=reports):
        c = channels.get(m.topic)
        if c is None:
            c = channels[m.topic] = ChannelInfo(m.topic, m.type_name, m.encoding, m.garbage, first_ns=m.log_time,
                                                last_ns=m.log_time, has_seq=m.has_seq)
            latencies[m.topic] = array("q")
        c.count += 1
        c.first_ns = min(c.first_ns, m.log_time)
        c.last_ns = max(c.last_ns, m.log_time)
        if c.has_seq:
            prev = last_seq.get(m.topic)
            if prev is not None:
                step = (m.sequence - prev) & 0xFFFFFFFF  # the MCAP sequence is the seq mod 2**32
                if step == 0 or step >= 1 << 31:
                    c.restarts += 1
                elif step > 1:
                    c.gaps += 1
                    c.missing += step - 1
                    if len(c.first_gaps) < 5:
                        c.first_gaps.append((m.log_time, prev, m.sequence))
            last_seq[m.topic] = m.sequence
        if not m.garbage and m.type_name and m.type_name != "LivelinessChange":  # liveliness has no stamp
            latencies[m.topic].append(m.log_time - m.publish_time)
        if "/goal/" in m.topic and (match := _GOAL_TOPIC.fullmatch(m.topic)):
            _count_goal(info, match, m, goal_ids)
        info.messages += 1
        info.start_ns = m.log_time if info.messages == 1 else min(info.start_ns, m.log_time)
        info.end_ns = max(info.end_ns, m.log_time)
    for topic, values in latencies.items():
        channels[topic].latency_ms = _percentiles(values)
    return info


def _count_goal(info: LogInfo, match: re.Match[str], m: LogMessage, seen: set[tuple[str, str]]) -> None:
    topic = f"{match['base']}/goal/*"
    g = info.goals.get(topic)
    if g is None:
        g = info.goals[topic] = GoalsInfo(topic, first_ns=m.log_time, last_ns=m.log_time)
    g.first_ns, g.last_ns = min(g.first_ns, m.log_time), max(g.last_ns, m.log_time)
    if (topic, match["id"]) not in seen:
        seen.add((topic, match["id"]))
        g.goals += 1
    if match["garbage"] or m.garbage:
        g.garbage += 1
    elif match["what"] == "request":
        g.requests += 1
    elif match["what"] == "feedback":
        g.feedback += 1
    else:
        g.results += 1
        try:
            status = str(decode(m).status)
        except Exception:  # an untyped or foreign result: counted, no status
            status = "?"
        g.statuses[status] = g.statuses.get(status, 0) + 1


def _fmt_time(ns: int) -> str:

    return datetime.fromtimestamp(ns / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def format_info(info: LogInfo) -> str:
    """A human-readable report of :func:`log_info`."""
    lines: list[str] = []
    for f in info.files:
        state = "complete" if f.complete else f"TRUNCATED ({f.error}); readable up to its last complete chunk"
        lines.append(f"{f.path}: {f.messages} messages, {state}")
    if not info.messages:
        lines.append("no messages")
        return "\n".join(lines)
    lines.append(f"span: {_fmt_time(info.start_ns)} .. {_fmt_time(info.end_ns)} ({info.duration_s:.3f} s), "
                 f"{info.messages} messages, {info.garbage} garbage")
    header = ("topic", "type", "count", "rate Hz", "seq gaps", "missing", "latency p50/p99 ms")
    keyed: list[tuple[str, tuple[str, ...]]] = []
    for c in info.channels.values():
        if "/goal/" in c.topic and _GOAL_TOPIC.fullmatch(c.topic):
            continue  # one row per hand below, not one per goal key
        kind = "GARBAGE" if c.garbage else (c.type_name or f"({c.encoding})")
        rate = "" if math.isnan(c.rate_hz) else f"{c.rate_hz:.1f}"
        gaps = (f"{c.gaps}" + (f" +{c.restarts} restarts" if c.restarts else "")) if c.has_seq else "-"
        lat = f"{c.latency_ms['p50']:.3f}/{c.latency_ms['p99']:.3f}" if c.latency_ms else "-"
        keyed.append((c.topic, (c.topic, kind, str(c.count), rate, gaps, str(c.missing) if c.has_seq else "-", lat)))
    for g in info.goals.values():
        parts = [f"{g.requests} requests", f"{g.feedback} feedback", f"{g.results} results"]
        if g.garbage:
            parts.append(f"{g.garbage} GARBAGE")
        keyed.append((g.topic, (g.topic, f"{g.goals} goals", str(g.count), "", "-", "-", ", ".join(parts))))
    rows = [header, *(row for _, row in sorted(keyed))]
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    for r in rows:
        cells = zip(r, widths, strict=True)
        lines.append("  ".join(v.ljust(w) if i < 2 else v.rjust(w) for i, (v, w) in enumerate(cells)))
    for g in info.goals.values():
        statuses = ", ".join(f"{n} {s}" for s, n in sorted(g.statuses.items(), key=lambda kv: (-kv[1], kv[0])))
        if statuses:
            lines.append(f"results on {g.topic}: {statuses}")
    for c in info.channels.values():
        for t, a, b in c.first_gaps:
            lines.append(f"gap on {c.topic} at {_fmt_time(t)}: seq {a} -> {b}")
    return "\n".join(lines)
