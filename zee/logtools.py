"""Working with recorded zee logs: ``log info``, ``log plot``, ``log export``, ``replay``.

* :func:`log_info` / ``zee log info``: channels, counts, rates, time span, ``seq`` gaps per key,
  publish-to-record latency; unfinished files are reported as truncated.
* :func:`plot_hand` / ``zee log plot --hand H``: set-point vs measured position per actuated joint,
  goals shaded by outcome (matplotlib, imported only here).
* :func:`export_json` / ``zee log export``: one finished JSON log for Foxglove (also merges rotated
  parts and recovers an unfinished file).
* :func:`replay` / ``zee replay``: republish on Zenoh with the recorded pacing, any speed, some keys.
* :func:`recorded_goals`, :func:`recorded_setpoints`: goals as seen on the bus (request, set-points,
  feedback, result) and the recorded references.
* :func:`replay_against_dummy` / ``zee replay --against-dummy``: the recorded goal requests re-sent,
  with their recorded timing, to a fresh stack with a simulated hand, and each goal's status and
  final positions compared (:func:`replay_goals_against_dummy`); for logs recorded before requests
  were published, the recorded set-points re-run on a dummy HAL (:func:`replay_setpoints_against_dummy`).

Every reader here goes through :func:`iter_log`, which streams MCAP records in file order with
the ``mcap`` package's ``StreamReader``. That one path reads finished files and files the recorder
never finished (``kill -9``, power loss) alike: an unfinished file yields every message of its
complete chunks and is then reported as *truncated* in its :class:`FileReport`; that is not an
error. A log may be split into parts (rotation): pass every part, or their directory.

The layout of a log (topics, channel metadata, timestamps) is described in :mod:`zee.recorder`.
"""

from __future__ import annotations

import argparse
import heapq
import math
import re
import struct
import sys
import threading
import time
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from schemas.hand import HandInfo
from schemas.messages import ErrorCode, GoalFeedback, GoalResult, GoalStatus, GraspGoal, HandState, JointSetpoint
from zee import bus
from zee.cliargs import non_negative
from zee.errors import ZeeError
from zee.recorder import (
    GARBAGE_SUFFIX,
    LIVELINESS_CHUNK,
    MCAP_MAGIC,
    MESSAGE_TYPES_BY_NAME,
    RAW_ENCODING,
    McapWriter,
    add_session_arguments,
    json_schema,
    key_space_from_args,
    open_session_from_args,
)
from zee.recorder import add_commands as add_record_command

__all__ = [
    "DEFAULT_TOLERANCE",
    "ChannelInfo",
    "DummyComparison",
    "DummyReplay",
    "ExportStats",
    "FileReport",
    "GoalComparison",
    "GoalReplay",
    "GoalsInfo",
    "LogError",
    "LogInfo",
    "LogMessage",
    "RecordedGoal",
    "ReplayStats",
    "add_commands",
    "cmd_export",
    "cmd_info",
    "cmd_plot",
    "cmd_replay",
    "compare_goals",
    "decode",
    "export_json",
    "format_goal_replay",
    "format_info",
    "format_setpoint_replay",
    "iter_log",
    "log_files",
    "log_info",
    "plot_hand",
    "recorded_goals",
    "recorded_setpoints",
    "replay",
    "replay_against_dummy",
    "replay_goals_against_dummy",
    "replay_setpoints_against_dummy",
]

RECORD_SIZE_LIMIT = 1 << 30  # a damaged length field must not make the reader allocate gigabytes


class LogError(ZeeError):
    """A log cannot be used: missing, not MCAP, or without what was asked (e.g. an unknown hand)."""

    code = "bad_log"


# =========================================================================== reading


@dataclass
class FileReport:
    """How reading one file went. ``complete`` False means truncated (readable up to ``messages``)."""

    path: Path
    complete: bool = False
    messages: int = 0
    error: str | None = None  # why reading stopped before the footer
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def truncated(self) -> bool:
        return not self.complete


@dataclass(frozen=True)
class LogMessage:
    """One recorded message with its channel's facts."""

    topic: str
    type_name: str  # "" when the key has no known type (and on garbage/raw channels)
    encoding: str  # MCAP message encoding: json | msgpack | application/octet-stream
    garbage: bool
    log_time: int  # receive time, ns
    publish_time: int  # message stamp (or Zenoh timestamp), ns
    sequence: int  # the message's seq mod 2**32 where the channel has zee.seq=true
    data: bytes
    channel: Channel

    @property
    def key(self) -> str:
        """The Zenoh key the payload was received on (garbage topics end in ``/@garbage``)."""
        return self.channel.metadata.get("zee.key", self.topic)

    @property
    def has_seq(self) -> bool:
        return self.channel.metadata.get("zee.seq") == "true"


def log_files(paths: Iterable[str | Path]) -> list[Path]:
    """Expand directories to their ``*.mcap`` files (sorted, so rotated parts follow their first file)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise LogError(f"no .mcap files in {p}")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise LogError(f"no such log: {p}")
    if not out:
        raise LogError("no log given")
    return out


_REPEATED_TYPES = frozenset({"HandInfo", "ActionCatalog"})  # latched: repeated at the start of every rotated part


def iter_log(
    paths: Iterable[str | Path],
    *,
    topics: Callable[[str], bool] | Iterable[str] | None = None,
    reports: list[FileReport] | None = None,
    repeats: bool = False,
) -> Iterator[LogMessage]:
    """Every message of the files, in file order (the recorder writes in arrival order).

    ``topics`` filters by topic (a set of topics or a predicate). A file that ends early (not
    finished) yields what its complete chunks hold; its :class:`FileReport`, appended to
    ``reports``, says so. A file that is not MCAP at all raises :class:`LogError`.

    Each rotated part starts with a copy of the latched messages (model, catalog) of the parts
    before it, so that it is readable alone; read together, a copy (same topic, times and bytes as
    a message already read) is skipped unless ``repeats``: each publication comes once.
    """
    if topics is None:
        wanted: Callable[[str], bool] = lambda _t: True  # noqa: E731
    elif callable(topics):
        wanted = topics
    else:
        topic_set = frozenset(topics)
        wanted = topic_set.__contains__
    seen: set[tuple[str, int, int, bytes]] = set()
    for path in log_files(paths):
        report = FileReport(path)
        if reports is not None:
            reports.append(report)
        for m in _iter_file(path, wanted, report):
            if not repeats and m.type_name in _REPEATED_TYPES and not m.garbage:
                ident = (m.topic, m.log_time, m.publish_time, m.data)
                if ident in seen:
                    continue
                seen.add(ident)
            yield m


def _end_of(path: Path) -> str:
    """Why a file without a footer ends where it does: after a complete record, or inside one (walks the
    top-level record headers: opcode, length)."""
    size = path.stat().st_size
    if size <= len(MCAP_MAGIC):
        return "not finished: the file holds no record (the recorder was killed before its first write)"
    offset = len(MCAP_MAGIC)
    with open(path, "rb") as f:
        while offset + 9 <= size:
            f.seek(offset + 1)
            length = int.from_bytes(f.read(8), "little")
            if offset + 9 + length > size:
                break
            offset += 9 + length
    if offset == size:
        return ("not finished: the file ends after a complete record, without summary or footer (the recorder "
                "was killed after its last flush, or is still writing)")
    return (f"not finished: the file ends inside a record at byte {size} of a record starting at byte {offset} "
            "(the recorder was killed while writing, or is still writing)")


def _iter_file(path: Path, wanted: Callable[[str], bool], report: FileReport) -> Iterator[LogMessage]:
    channels: dict[int, tuple[Channel, str, bool, bool]] = {}  # id -> (channel, type, garbage, wanted)
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT)
        try:
            for record in reader.records:
                if isinstance(record, Message):
                    info = channels.get(record.channel_id)
                    if info is None:
                        raise McapError(f"message on unknown channel {record.channel_id}")
                    channel, type_name, garbage, keep = info
                    report.messages += 1
                    if keep:
                        yield LogMessage(channel.topic, type_name, channel.message_encoding, garbage,
                                         record.log_time, record.publish_time, record.sequence, record.data, channel)
                elif isinstance(record, Channel):
                    if record.id not in channels:
                        meta = record.metadata
                        channels[record.id] = (record, meta.get("zee.type", ""), meta.get("zee.garbage") == "true",
                                               wanted(record.topic))
                elif isinstance(record, Metadata) and record.name == "zee":
                    report.metadata = dict(record.metadata)
                elif isinstance(record, Footer):
                    report.complete = True
                elif isinstance(record, Schema):
                    pass  # types come from channel metadata; schemas are for other tools
        except (EndOfFile, struct.error):  # the mcap reader unpacks a short field without checking its length
            report.error = _end_of(path)
        except McapError as e:
            if report.messages == 0 and "magic" in str(e).lower():
                raise LogError(f"{path}: not an MCAP file ({e})") from None
            report.error = f"damaged after {report.messages} messages: {e}"
        except Exception as e:  # a corrupt chunk (decompression, CRC) must not hide what was read
            report.error = f"damaged after {report.messages} messages: {type(e).__name__}: {e}"


@cache
def _decoder(type_name: str, encoding: str) -> Any:
    msg_type = MESSAGE_TYPES_BY_NAME.get(type_name)
    if encoding == "msgpack":
        return msgspec.msgpack.Decoder(msg_type) if msg_type else msgspec.msgpack.Decoder()
    return msgspec.json.Decoder(msg_type) if msg_type else msgspec.json.Decoder()


def decode(msg: LogMessage) -> Any:
    """The message as its zee type (or plain Python data on an untyped channel); raw bytes for garbage."""
    if msg.garbage or msg.encoding == RAW_ENCODING:
        return msg.data
    return _decoder(msg.type_name, msg.encoding).decode(msg.data)


# =========================================================================== info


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


def _percentiles(values: array) -> dict[str, float]:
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
    latencies: dict[str, array] = {}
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
    from datetime import UTC, datetime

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


# =========================================================================== goals and set-points

DEFAULT_TOLERANCE = 0.02  # rad (or m): a replayed goal's final positions this close to the recorded ones match
STOP_MOTION_MIN = 1e-3  # rad (or m): a goal stopped after moving less than this is stopped by time, not by position
STOP_WAIT_MAX_S = 3.0  # a preempt or cancel waits at most this long past its recorded time for the position
_GOAL_MESSAGES = frozenset({"GraspGoal", "JointSetpoint", "GoalFeedback", "GoalResult"})


@dataclass
class RecordedGoal:
    """One grasp goal as seen on the bus: its request, set-points, feedback and result.

    ``request`` is the :class:`GraspGoal` the commander published on ``goal/<id>/request`` when it
    accepted the goal; None in logs recorded before requests were published, and for a goal accepted
    before the recording started.
    """

    hand: str
    goal_id: str
    first_ns: int  # first request, set-point or feedback of the goal (log time)
    last_setpoint_ns: int | None = None
    result_ns: int | None = None
    setpoints: int = 0
    targets: dict[str, float] = field(default_factory=dict)  # last reference of every joint it drove
    progress: float | None = None
    phases: list[tuple[int, str]] = field(default_factory=list)  # (log time, phase) at each change
    result: GoalResult | None = None
    request: GraspGoal | None = None
    request_ns: int | None = None  # log time of the request

    @property
    def status(self) -> str | None:
        return self.result.status.value if self.result else None

    @property
    def end_ns(self) -> int:
        times = (self.first_ns, self.request_ns, self.last_setpoint_ns, self.result_ns)
        return max(t for t in times if t is not None)


def _hand_topic_filter(space: bus.KeySpace, hand: str | None) -> Callable[[str], bool]:
    def wanted(topic: str) -> bool:
        parts = space.split(topic)
        return parts is not None and (hand is None or parts[0] == hand)

    return wanted


def recorded_goals(
    paths: Iterable[str | Path], hand: str | None = None, *, space: bus.KeySpace | None = None
) -> list[RecordedGoal]:
    """Every goal of ``hand`` (or of every hand), in order of first appearance."""
    space = space or bus.KeySpace()
    goals: dict[tuple[str, str], RecordedGoal] = {}
    for m in iter_log(paths, topics=_hand_topic_filter(space, hand)):
        if m.garbage or m.type_name not in _GOAL_MESSAGES:
            continue
        parts = space.split(m.topic)
        assert parts is not None
        msg = decode(m)
        if isinstance(msg, GraspGoal):
            goal_id: str | None = parts[1].split("/")[1]  # goal/<id>/request: the id is in the key only
        else:
            goal_id = msg.goal_id
        if goal_id is None:
            continue  # a reference not tied to a goal (a hold, a manual jog)
        goal = goals.get((parts[0], goal_id))
        if goal is None:
            goal = goals[(parts[0], goal_id)] = RecordedGoal(parts[0], goal_id, m.log_time)
        if isinstance(msg, GraspGoal):
            if goal.request is None:
                goal.request, goal.request_ns = msg, m.log_time
        elif isinstance(msg, JointSetpoint):
            goal.setpoints += 1
            goal.last_setpoint_ns = m.log_time
            goal.targets.update(zip(msg.names, msg.position, strict=True))
        elif isinstance(msg, GoalFeedback):
            goal.progress = msg.progress
            if msg.phase is not None and (not goal.phases or goal.phases[-1][1] != msg.phase):
                goal.phases.append((m.log_time, msg.phase))
        else:
            goal.result, goal.result_ns = msg, m.log_time
    return list(goals.values())


def recorded_setpoints(
    paths: Iterable[str | Path], hand: str, *, space: bus.KeySpace | None = None
) -> list[tuple[int, JointSetpoint]]:
    """``(log time, set-point)`` of ``hand`` in recorded order: the input to re-run against a HAL."""
    space = space or bus.KeySpace()
    topic = space.hand(hand).setpoint
    return [(m.log_time, decode(m)) for m in iter_log(paths, topics={topic})]


@dataclass
class GoalComparison:
    """A recorded goal against its replay: the status, and the final positions (``GoalResult.positions``)."""

    goal_id: str
    recorded_status: str | None
    replayed_status: str | None
    max_position_error: float | None  # max |recorded - replayed| over joints in both results
    replayed_goal_id: str | None = None
    missing_joints: list[str] = field(default_factory=list)  # in the positions of one result only
    tolerance: float = DEFAULT_TOLERANCE
    compared: bool = True  # False when the recording has nothing to compare with (no result recorded)
    offset_s: float | None = None  # recorded request time after the first request
    spacing_error_ms: float | None = None  # replayed minus recorded time since the previous request
    note: str = ""

    @property
    def same(self) -> bool:
        return self.recorded_status == self.replayed_status

    @property
    def positions_match(self) -> bool:
        error = self.max_position_error
        return not self.missing_joints and (error is None or error <= self.tolerance)

    @property
    def matches(self) -> bool:
        return self.same and self.positions_match

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "same": self.same, "positions_match": self.positions_match, "matches": self.matches}


def _position_difference(a: GoalResult | None, b: GoalResult | None) -> tuple[float | None, list[str]]:
    """Max |a - b| over the joints of both results, and the joints only one of them has."""
    if a is None or b is None:
        return None, []
    common = a.positions.keys() & b.positions.keys()
    missing = sorted(a.positions.keys() ^ b.positions.keys())
    err = max((abs(a.positions[j] - b.positions[j]) for j in common), default=None)
    return err, missing


def compare_goals(recorded: Sequence[RecordedGoal], replayed: Sequence[RecordedGoal], *,
                  tolerance: float = DEFAULT_TOLERANCE) -> list[GoalComparison]:
    """Pair goals in order (ids differ between runs) and compare outcomes and final positions."""
    out: list[GoalComparison] = []
    for a, b in zip(recorded, replayed, strict=False):
        err, missing = _position_difference(a.result, b.result)
        out.append(GoalComparison(a.goal_id, a.status, b.status, err, b.goal_id, missing, tolerance,
                                  compared=a.result is not None))
    return out


@dataclass
class GoalReplay:
    """The recorded goal requests of one hand re-sent to a fresh dummy stack, goal by goal."""

    hand: str
    description: str
    tolerance: float
    goals: list[GoalComparison]  # in recorded request order
    skipped: list[str]  # recorded goals without a request (accepted before the recording started): not re-sent
    cancels: int  # cancel requests re-issued (at the recorded result time of cancelled goals)
    max_lag_ms: float  # worst lateness of a request or cancel against its recorded spacing (waits included)
    mode: str = "goals"

    @property
    def compared(self) -> list[GoalComparison]:
        return [c for c in self.goals if c.compared]

    @property
    def ok(self) -> bool:
        """Every goal with a recorded result reproduced (and at least one had one)."""
        return bool(self.compared) and all(c.matches for c in self.compared)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["goals"] = [c.to_dict() for c in self.goals]
        out["ok"] = self.ok
        return out


@dataclass
class DummyComparison:
    """One recorded goal against the dummy HAL driven by the same set-points."""

    goal_id: str
    recorded_status: str | None
    errors: dict[str, float]  # recorded minus dummy measured position at the goal's end, per joint

    @property
    def max_error(self) -> float | None:
        return max((abs(e) for e in self.errors.values()), default=None)


@dataclass
class DummyReplay:
    setpoints: int  # recorded set-points sent to the dummy
    states: int  # dummy states received meanwhile
    goals: list[DummyComparison]
    tracking_rms: dict[str, float]  # RMS of recorded minus dummy measured position over the run, per joint
    mode: str = "setpoints"

    def within(self, tolerance: float) -> bool:
        """Every goal compared, at its end, within ``tolerance`` of the recorded hand (and at least one)."""
        errors = [g.max_error for g in self.goals if g.max_error is not None]
        return bool(errors) and all(e <= tolerance for e in errors)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _dummy_source(description: str, hand: str) -> str:
    """``HAND=URDF,SRDF`` for the dummy, named as the recorded hand (a bundled name is expanded)."""
    from zee.hands import bundled

    if "=" not in description:
        hands = bundled()
        if description not in hands:
            raise LogError(f"'{description}' is not a bundled hand ({', '.join(hands)}); use URDF,SRDF")
        urdf, srdf = hands[description]
        return f"{hand}={urdf},{srdf}"
    name = description.partition("=")[0]
    if name != hand:
        raise LogError(f"the dummy must run as the recorded hand '{hand}', not '{name}'")
    return description


def _at(times: Sequence[int], values: Sequence[dict[str, float]], t: int) -> dict[str, float] | None:
    """The last value at or before ``t`` (times sorted)."""
    import bisect

    i = bisect.bisect_right(times, t) - 1
    return values[i] if i >= 0 else None


def replay_against_dummy(
    paths: Iterable[str | Path],
    hand: str,
    description: str,
    *,
    speed: float = 1.0,
    port: int | None = None,
    obstacle: str | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    timeout_s: float = 60.0,
) -> GoalReplay | DummyReplay:
    """``zee replay --against-dummy``: :func:`replay_goals_against_dummy` when the log holds goal
    requests of ``hand``, else (a log recorded before the commander published them)
    :func:`replay_setpoints_against_dummy`. ``speed`` paces the set-point mode only: goals replay in
    real time, since the commander's trajectories and deadlines do.
    """
    files = log_files(paths)
    goals = recorded_goals(files, hand)
    if any(g.request is not None for g in goals):
        return replay_goals_against_dummy(files, hand, description, port=port, obstacle=obstacle,
                                          tolerance=tolerance, timeout_s=timeout_s, recorded=goals)
    return replay_setpoints_against_dummy(files, hand, description, speed=speed, port=port, obstacle=obstacle,
                                          timeout_s=timeout_s, recorded=goals)


def replay_goals_against_dummy(
    paths: Iterable[str | Path],
    hand: str,
    description: str,
    *,
    port: int | None = None,
    obstacle: str | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    timeout_s: float = 60.0,
    grace_s: float = 5.0,
    recorded: Sequence[RecordedGoal] | None = None,
) -> GoalReplay:
    """Re-send the recorded goal requests of ``hand`` to a fresh stack and compare the results.

    The stack is :class:`zee.stack.Stack` on ``port`` (free by default: a private loopback mesh): an
    extractor serving ``description`` (a bundled hand name, or ``HAND=URDF,SRDF``) as ``hand``, a
    commander, and a dummy HAL (with the virtual ``obstacle``). Requests go out in recorded order with
    their recorded spacing (request log times), so a goal preempted in the recording is preempted
    again at the same point of its motion. Order of events beats the clock: a goal that had ended
    (other than preempted) before a later request was recorded must end before that request is
    re-sent (a replayed goal a few ms slower would be preempted instead), and an event that goes out
    late delays the following ones by as much, keeping their spacing. Cancel requests are not on the
    bus: a goal whose recorded result is ``cancelled`` is cancelled at its recorded result time.
    Position beats the clock too: an event that stopped a moving goal (the request that preempted it,
    the cancel) goes out when the replayed goal has moved as far as the recorded one had when it was
    stopped (its recorded result positions, on the joint that moved most; at most
    :data:`STOP_WAIT_MAX_S` past its recorded time), since how far a goal gets in a given time
    depends on how busy the host is; the same log then gets the same verdict run after run.
    Deadlines run in the commander, as they did. Each replayed goal gets until its recorded result
    time plus ``grace_s`` to finish.

    A goal matches when its replayed status equals the recorded one and its final positions
    (``GoalResult.positions``) cover the same joints, each within ``tolerance`` (rad or m). Goals
    without a recorded result are replayed but not compared. The dummy starts from a fresh dummy's
    pose: a log that did not (a real hand left half-closed) can differ on goals that stop short of
    their target (preempted, cancelled, deadline).
    """
    from zee.client import HandClient
    from zee.stack import Stack

    files = log_files(paths)
    space = bus.KeySpace()
    goals = list(recorded) if recorded is not None else recorded_goals(files, hand, space=space)
    requested = sorted((g for g in goals if g.request is not None and g.request_ns is not None),
                       key=lambda g: g.request_ns or 0)
    if not requested:
        raise LogError(f"no goal requests of hand {hand!r} in {', '.join(map(str, files))}")
    skipped = [g.goal_id for g in goals if g.request is None]
    source = _dummy_source(description, hand)
    t0 = requested[0].request_ns or 0
    events: list[tuple[int, int, int]] = []  # (ns after the first request, 0 send | 1 cancel, goal index)
    for i, g in enumerate(requested):
        start = g.request_ns or 0
        events.append((start - t0, 0, i))
        if g.result is not None and g.result.status == GoalStatus.CANCELLED and g.result_ns is not None:
            events.append((max(g.result_ns, start) - t0, 1, i))
    events.sort()

    # Causality beats the clock: a goal that had ended (other than preempted, which the next request itself
    # does) before a later request was accepted must end before that request is re-sent, or a replayed goal
    # a little slower than the recorded one would be preempted instead of finishing.
    ended_before = sorted((g.result_ns, i) for i, g in enumerate(requested)
                          if g.result_ns is not None and g.status != GoalStatus.PREEMPTED)

    new_ids: dict[int, str] = {}
    notes: dict[int, str] = {}
    results: dict[int, GoalResult | None] = {}
    arrivals: dict[str, int] = {}  # replayed goal id -> monotonic ns its request was seen on the bus
    cancels = 0
    max_lag_ms = 0.0
    with Stack(port or bus.free_port()) as stack:
        stack.extractor(source)
        stack.commander()
        stack.hal_dummy(source, obstacle=obstacle)
        try:
            stack.wait_ready(hand, timeout=timeout_s)
        except (TimeoutError, RuntimeError) as e:
            raise LogError(f"the dummy stack for {hand} did not come up: {e}") from None
        session = stack.session
        assert session is not None
        keys = space.hand(hand)

        def on_request(sample: zenoh.Sample) -> None:
            arrivals.setdefault(str(sample.key_expr).split("/")[-2], time.monotonic_ns())

        sub = session.declare_subscriber(keys.goal_requests, on_request)
        measured: dict[str, float] = {}  # the dummy's latest positions

        def on_state(st: HandState, _sample: zenoh.Sample) -> None:
            measured.update(zip(st.names, st.position, strict=True))

        states = bus.TypedSubscriber(session, keys.state, HandState, on_state)
        started: dict[int, dict[str, float]] = {}  # goal index -> measured positions when its request went out

        def stopped_at_recorded_position(j: int, latest_s: float) -> None:
            """Wait until replayed goal ``j`` has moved as far as the recorded one had when something stopped it
            (a preempting request, a cancel), on its joint that moved most; at the latest until ``latest_s``."""
            recorded_result, start = requested[j].result, started.get(j, {})
            if recorded_result is None:
                return
            moves = {q: p - start[q] for q, p in recorded_result.positions.items() if q in start}
            joint = max(moves, key=lambda q: abs(moves[q]), default=None)
            if joint is None or abs(moves[joint]) < STOP_MOTION_MIN:
                time.sleep(max(0.0, latest_s - time.monotonic()))  # it hardly moved: time is all there is
                return
            target, sign = recorded_result.positions[joint], math.copysign(1.0, moves[joint])
            while time.monotonic() < latest_s and (measured.get(joint, target) - target) * sign < 0:
                time.sleep(0.0005)

        try:
            with HandClient(session, hand, space) as client:
                wall0 = 0.0  # monotonic time of the first request; shifted by every late event (keeps the spacing)

                def due(offset_ns: int) -> float:
                    return wall0 + offset_ns / 1e9

                def result_of(i: int) -> GoalResult | None:
                    recorded_end = requested[i].result_ns
                    end = (recorded_end if recorded_end is not None else t0 + events[-1][0]) - t0
                    return client.wait(new_ids[i], max(0.0, due(end) + grace_s - time.monotonic()))

                k = 0
                ready_by = time.monotonic() + timeout_s
                for n, (offset, kind, i) in enumerate(events):
                    if kind == 0:
                        while k < len(ended_before) and ended_before[k][0] < (requested[i].request_ns or 0):
                            j = ended_before[k][1]
                            if j in new_ids and j not in results and (r := result_of(j)) is not None:
                                results[j] = r
                            k += 1
                    # What this event stops, if anything: the goal it preempts, or the goal it cancels.
                    stops = (i - 1 if kind == 0 and i and requested[i - 1].status == GoalStatus.PREEMPTED else
                             i if kind == 1 else None)
                    if n and stops is not None and stops in new_ids:
                        # Where a moving goal was stopped depends on how fast it moved, which a busy host changes:
                        # the event goes out when the replayed goal is where the recorded one was stopped.
                        stopped_at_recorded_position(stops, due(offset) + STOP_WAIT_MAX_S)
                        wall0 = time.monotonic() - offset / 1e9  # the following events keep their spacing from here
                    elif n:
                        delay = due(offset) - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        else:
                            max_lag_ms = max(max_lag_ms, -delay * 1e3)
                            wall0 -= delay
                    if kind == 0:
                        request = requested[i].request
                        assert request is not None
                        started[i] = dict(measured)
                        while True:
                            sent_at = time.monotonic()
                            try:
                                new_ids[i] = client.send(request)
                            except bus.RpcError as e:
                                # Alive is not yet fed: the commander may not have had a state of the HAL.
                                if not n and e.code == ErrorCode.NO_HAL and sent_at < ready_by:
                                    time.sleep(0.05)
                                    continue
                                notes[i] = f"not accepted: {e}"
                            break
                        if not n:
                            wall0 = sent_at
                    elif i in new_ids:
                        try:
                            client.cancel(new_ids[i])
                            cancels += 1
                        except bus.RpcError as e:
                            notes[i] = f"cancel refused ({e})"  # it had already ended
                for i in range(len(requested)):
                    if i not in new_ids:
                        results[i] = None
                    elif results.get(i) is None:
                        results[i] = result_of(i)
                    if results[i] is None and i not in notes:
                        notes[i] = f"no result within {grace_s:g} s of the recorded one"
        finally:
            sub.undeclare()
            states.close()

    comparisons: list[GoalComparison] = []
    for i, g in enumerate(requested):
        result = results.get(i)
        err, missing = _position_difference(g.result, result)
        new_id = new_ids.get(i)
        offset = (g.request_ns or 0) - t0
        spacing: float | None = None
        previous = new_ids.get(i - 1) if i else None
        if i and new_id in arrivals and previous in arrivals:
            assert new_id is not None and previous is not None
            recorded_gap = (g.request_ns or 0) - (requested[i - 1].request_ns or 0)
            spacing = ((arrivals[new_id] - arrivals[previous]) - recorded_gap) / 1e6
        note = notes.get(i, "")
        if g.result is None:
            note = "; ".join(filter(None, [note, "no recorded result (still running when the log ended)"]))
        comparisons.append(GoalComparison(
            g.goal_id, g.status, result.status.value if result else None, err, new_id, missing, tolerance,
            compared=g.result is not None, offset_s=offset / 1e9, spacing_error_ms=spacing, note=note))
    return GoalReplay(hand, description, tolerance, comparisons, skipped, cancels, max_lag_ms)


def replay_setpoints_against_dummy(
    paths: Iterable[str | Path],
    hand: str,
    description: str,
    *,
    speed: float = 1.0,
    port: int | None = None,
    obstacle: str | None = None,
    settle_s: float = 0.5,
    timeout_s: float = 60.0,
    recorded: Sequence[RecordedGoal] | None = None,
) -> DummyReplay:
    """Drive a dummy HAL of ``hand`` with the recorded set-points and compare it with the recorded hand.

    The fallback of ``zee replay --against-dummy`` for logs without goal requests. ``description`` is
    a bundled hand name or ``URDF,SRDF`` files as ``HAND=URDF,SRDF`` (the dummy is started as
    ``hand``, the recorded id). The dummy runs in its own loopback mesh on ``port`` (free by default)
    through :class:`zee.stack.Stack`; set-points go out with the recorded pacing divided by ``speed``.
    Compared: the measured positions at the end of every recorded goal, and the RMS of the
    difference over the whole run. The commander is not re-run: this checks the hand (simulation vs
    reality) under the same references.
    """
    from zee.stack import Stack

    files = log_files(paths)
    space = bus.KeySpace()
    keys = space.hand(hand)
    setpoints = recorded_setpoints(files, hand, space=space)
    if not setpoints:
        raise LogError(f"no set-points of hand {hand!r} in {', '.join(map(str, files))}")
    rec_t: list[int] = []
    rec_q: list[dict[str, float]] = []
    for m in iter_log(files, topics={keys.state}):
        st = decode(m)
        rec_t.append(m.log_time)
        rec_q.append(dict(zip(st.names, st.position, strict=True)))
    goals = list(recorded) if recorded is not None else recorded_goals(files, hand, space=space)
    source = _dummy_source(description, hand)

    echoed: list[int] = []  # arrival (monotonic ns) of our own set-points: anchors replay time to log time
    dummy: list[tuple[int, dict[str, float]]] = []
    with Stack(port or bus.free_port()) as stack:
        stack.hal_dummy(source, obstacle=obstacle)
        try:
            stack.wait_ready(hand, timeout=timeout_s, services=("hal",))
        except (TimeoutError, RuntimeError) as e:
            raise LogError(f"the dummy HAL for {hand} did not come up: {e}") from None
        session = stack.session
        assert session is not None
        subs = [
            bus.TypedSubscriber(session, keys.state, HandState, lambda st, _s: dummy.append(
                (time.monotonic_ns(), dict(zip(st.names, st.position, strict=True))))),
            bus.TypedSubscriber(session, keys.setpoint, JointSetpoint, lambda _sp, _s: echoed.append(
                time.monotonic_ns())),
        ]
        try:
            replay(session, files, speed=speed, keys=[keys.setpoint])
            time.sleep(settle_s)
        finally:
            for sub in subs:
                sub.close()
    if not echoed or not dummy:
        raise LogError("the dummy HAL published nothing while the set-points were replayed")
    anchor_log, anchor_wall = setpoints[0][0], echoed[0]
    scale = speed if 0 < speed < math.inf else 1.0
    dummy_t = [anchor_log + int((t - anchor_wall) * scale) for t, _ in dummy]
    dummy_q = [q for _, q in dummy]

    comparisons: list[DummyComparison] = []
    for g in goals:
        end = g.result_ns or g.end_ns
        a, b = _at(rec_t, rec_q, end), _at(dummy_t, dummy_q, end)
        errors = {j: a[j] - b[j] for j in a.keys() & b.keys()} if a and b else {}
        comparisons.append(DummyComparison(g.goal_id, g.status, dict(sorted(errors.items()))))
    sums: dict[str, float] = {}
    n = 0
    last = setpoints[-1][0]
    for t, q in zip(rec_t, rec_q, strict=True):
        if not anchor_log <= t <= last:
            continue
        other = _at(dummy_t, dummy_q, t)
        if other is None:
            continue
        n += 1
        for j in q.keys() & other.keys():
            sums[j] = sums.get(j, 0.0) + (q[j] - other[j]) ** 2
    rms = {j: math.sqrt(v / n) for j, v in sorted(sums.items())} if n else {}
    return DummyReplay(len(setpoints), len(dummy), comparisons, rms)


# =========================================================================== plot


def _goal_color(status: str | None) -> str:
    if status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT):
        return "tab:green"
    if status is None:
        return "tab:gray"  # no result recorded (still running when the log ended)
    if status in (GoalStatus.CANCELLED, GoalStatus.PREEMPTED):
        return "tab:orange"
    return "tab:red"


def plot_hand(
    paths: Iterable[str | Path],
    hand: str,
    output: str | Path,
    *,
    width: int = 1600,
    height: int = 900,
    joints: Sequence[str] | None = None,
    space: bus.KeySpace | None = None,
) -> Path:
    """PNG of ``width`` x ``height`` px: set-point vs measured position per actuated joint over time,
    goal phases shaded (green: succeeded/holding, orange: cancelled/preempted, red: failed, grey:
    no result). Actuated joints come from the recorded model, else from the set-points."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise LogError("log plot needs matplotlib: pip install matplotlib") from None
    if width < 200 or height < 150:
        raise LogError("the plot needs at least 200 x 150 pixels")
    space = space or bus.KeySpace()
    paths = log_files(paths)
    keys = space.hand(hand)
    state_t: list[int] = []
    measured: dict[str, list[tuple[int, float]]] = {}
    reference: dict[str, list[tuple[int, float]]] = {}
    actuated: list[str] | None = None
    start: int | None = None
    for m in iter_log(paths, topics=_hand_topic_filter(space, hand)):
        start = m.log_time if start is None else min(start, m.log_time)
        if m.garbage:
            continue
        if m.topic == keys.state:
            st: HandState = decode(m)
            state_t.append(m.log_time)
            for name, q in zip(st.names, st.position, strict=True):
                measured.setdefault(name, []).append((m.log_time, q))
        elif m.topic == keys.setpoint:
            sp: JointSetpoint = decode(m)
            for name, q in zip(sp.names, sp.position, strict=True):
                reference.setdefault(name, []).append((m.log_time, q))
        elif m.topic == keys.model:
            info: HandInfo = decode(m)
            actuated = list(info.actuated)
    if start is None or (not measured and not reference):
        raise LogError(f"no state or set-point of hand {hand!r} in {', '.join(map(str, paths))}")
    names = list(joints) if joints else (actuated or list(reference) or list(measured))
    names = [n for n in names if n in measured or n in reference]
    if not names:
        raise LogError(f"none of the joints {list(joints or [])} was recorded for hand {hand!r}")
    goals = recorded_goals(paths, hand, space=space)

    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    t0 = start
    for ax, name in zip(axes, names, strict=True):
        for g in goals:
            a, b = (g.first_ns - t0) / 1e9, (g.end_ns - t0) / 1e9
            ax.axvspan(a, max(b, a + 1e-3), color=_goal_color(g.status), alpha=0.15, lw=0)
            for t, _phase in g.phases[1:]:
                ax.axvline((t - t0) / 1e9, color=_goal_color(g.status), lw=0.6, ls=":")
        if name in measured:
            xs, ys = zip(*measured[name], strict=True)
            ax.plot([(x - t0) / 1e9 for x in xs], ys, color="tab:blue", lw=1.0, label="measured")
        if name in reference:
            xs, ys = zip(*reference[name], strict=True)
            ax.step([(x - t0) / 1e9 for x in xs], ys, where="post", color="tab:red", lw=1.0, ls="--",
                    label="set-point")
        ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncols=2)
    if goals:
        top = axes[0]
        for g in goals:
            label = f"{g.goal_id[:8]} {g.status or 'running'}"
            top.annotate(label, ((g.first_ns - t0) / 1e9, 1.0), xycoords=("data", "axes fraction"),
                         fontsize=6, va="bottom", color=_goal_color(g.status), annotation_clip=False)
    axes[-1].set_xlabel("time since log start [s]")
    fig.suptitle(f"hand {hand}: set-point vs measured ({', '.join(p.name for p in paths)})", fontsize=9)
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, format="png")  # no bbox_inches: the PNG is exactly width x height
    return out


# =========================================================================== replay


@dataclass
class ReplayStats:
    published: int = 0
    skipped: int = 0  # filtered out, liveliness, or garbage without include_garbage
    duration_s: float = 0.0
    max_lag_ms: float = 0.0  # how late the worst message went out against its schedule
    per_key: dict[str, int] = field(default_factory=dict)


_STAMPED = ("HandState", "JointSetpoint", "GoalFeedback", "GoalResult")
_LATCHED = ("HandInfo", "ActionCatalog")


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


# =========================================================================== export


@dataclass
class ExportStats:
    messages: int = 0
    converted: int = 0  # msgpack messages turned into JSON
    files: list[FileReport] = field(default_factory=list)
    invalid: int = 0  # typed messages that are not valid JSON of their type (NaN, ±inf): kept raw on <key>/@garbage
    late: int = 0  # messages older than one already written, beyond the reordering window: written late


EXPORT_REORDER_NS = 100_000_000  # messages up to 0.1 s out of (log time) order in the input are put back in order
EXPORT_REORDER_MAX = 50_000  # ... within this many buffered messages


def _in_time_order(messages: Iterable[LogMessage]) -> Iterator[tuple[LogMessage, bool]]:
    """``messages`` re-sorted by log time within a bounded window; each with True if it still came late."""
    heap: list[tuple[int, int, LogMessage]] = []
    last = -1
    for n, m in enumerate(messages):
        heapq.heappush(heap, (m.log_time, n, m))
        while heap and (heap[0][0] <= m.log_time - EXPORT_REORDER_NS or len(heap) > EXPORT_REORDER_MAX):
            t, _, out = heapq.heappop(heap)
            yield out, t < last
            last = max(last, t)
    while heap:
        t, _, out = heapq.heappop(heap)
        yield out, t < last
        last = max(last, t)


def export_json(paths: Iterable[str | Path], output: str | Path, *, compression: str = "zstd",
                chunk_size: int = 256 * 1024) -> ExportStats:
    """Write one finished, indexed, JSON log from ``paths`` (msgpack logs, rotated parts, or an
    unfinished file: export doubles as recovery). Channels keep their topics and metadata.

    * Rotated parts merge into one log: each latched message once (:func:`iter_log`), messages and
      chunks in log-time order (the recorder writes in that order; older logs are re-sorted within
      :data:`EXPORT_REORDER_NS`).
    * Every JSON message validates against the JSON Schema of its channel: a recorded message that
      does not (a non-finite float, which JSON cannot hold and would become ``null``, in a log
      recorded before zee refused them at decode) goes to its key's ``@garbage`` channel as the raw
      recorded bytes, counted in ``invalid``.
    * The ``zee`` metadata of the first file is kept, with ``store=json`` and the source files in
      ``exported_from``.
    """
    out = Path(output)
    if out.exists():
        raise LogError(f"{out} exists; refusing to overwrite")
    files = log_files(paths)
    stats = ExportStats()
    encoder = msgspec.json.Encoder()
    schema_ids: dict[str, int] = {}
    channel_ids: dict[tuple[str, str], int] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "xb") as f:
        writer = McapWriter(f, compression=compression, chunk_size=chunk_size)  # type: ignore[arg-type]

        def channel(topic: str, encoding: str, type_name: str, metadata: dict[str, str]) -> int:
            cid = channel_ids.get((topic, encoding))
            if cid is None:
                sid = 0
                msg_type = MESSAGE_TYPES_BY_NAME.get(type_name)
                if msg_type is not None and encoding == "json":
                    sid = schema_ids.get(type_name) or writer.add_schema(type_name, "jsonschema",
                                                                         json_schema(msg_type))
                    schema_ids[type_name] = sid
                cid = channel_ids[(topic, encoding)] = writer.add_channel(topic, encoding, sid, metadata)
            return cid

        metadata_written = False
        for m, late in _in_time_order(iter_log(files, reports=stats.files)):
            if not metadata_written:
                # Written before the first chunk; read from the first file once iter_log has opened it.
                meta = dict(stats.files[0].metadata) if stats.files else {}
                meta.update(store="json", exported_from=",".join(p.name for p in files))
                writer.add_metadata("zee", meta)
                metadata_written = True
            data, encoding, topic, metadata = m.data, m.encoding, m.topic, m.channel.metadata
            if m.type_name and not m.garbage and encoding in ("msgpack", "json"):
                try:
                    msg = decode(m)
                    data = encoder.encode(msg)
                    _decoder(m.type_name, "json").decode(data)  # NaN became null: not of its type any more
                    stats.converted += encoding == "msgpack"
                    encoding = "json"
                except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as e:
                    stats.invalid += 1
                    data, encoding, topic = m.data, RAW_ENCODING, m.key + GARBAGE_SUFFIX
                    metadata = {"zee.key": m.key, "zee.garbage": "true", "zee.expected": m.type_name,
                                "zee.recorded_encoding": m.encoding, "zee.reason": f"export: {e}"[:200]}
            elif encoding == "msgpack":  # an untyped key recorded as msgpack
                data, encoding = encoder.encode(decode(m)), "json"
                stats.converted += 1
            stats.late += late
            writer.add_message(channel(topic, encoding, m.type_name, metadata), m.sequence, m.log_time,
                               m.publish_time, data)
            stats.messages += 1
        if not metadata_written:
            meta = dict(stats.files[0].metadata) if stats.files else {}
            writer.add_metadata("zee", {**meta, "store": "json", "exported_from": ",".join(p.name for p in files)})
        writer.finish()
    return stats


# =========================================================================== CLI


def cmd_info(args: argparse.Namespace) -> int:
    info = log_info(args.logs)
    if args.json:
        sys.stdout.buffer.write(msgspec.json.encode(info.to_dict()) + b"\n")
    else:
        print(format_info(info))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    output = args.output or f"{Path(log_files(args.logs)[0]).stem}-{args.hand}.png"
    path = plot_hand(args.logs, args.hand, output, width=args.width, height=args.height, joints=args.joint,
                     space=key_space_from_args(args))
    print(path)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    stats = export_json(args.logs, args.output)
    truncated = [str(f.path) for f in stats.files if f.truncated]
    print(f"wrote {args.output}: {stats.messages} messages ({stats.converted} converted from msgpack)"
          + (f"; recovered from unfinished {', '.join(truncated)}" if truncated else ""), file=sys.stderr)
    return 0


def _table(rows: Sequence[Sequence[str]], right: Sequence[int] = ()) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(v.rjust(w) if i in right else v.ljust(w) for i, (v, w) in enumerate(zip(r, widths, strict=True)))
            .rstrip() for r in rows]


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_goal_replay(r: GoalReplay) -> str:
    """The per-goal table of :func:`replay_goals_against_dummy`."""
    lines = [f"hand {r.hand}: {len(r.goals)} recorded goal requests re-sent to a fresh dummy stack "
             f"({r.description}), tolerance {r.tolerance:g}"]
    rows = [("#", "recorded goal", "at s", "gap err ms", "recorded", "replayed", "max |dq|", "match", "note")]
    for k, c in enumerate(r.goals, 1):
        verdict = ("ok" if c.matches else "MISMATCH") if c.compared else "-"
        if c.missing_joints:
            c_note = f"joints in one result only: {', '.join(c.missing_joints)}"
            note = f"{c.note}; {c_note}" if c.note else c_note
        else:
            note = c.note
        rows.append((str(k), c.goal_id, f"{c.offset_s or 0.0:.3f}", _num(c.spacing_error_ms, "+.1f"),
                     c.recorded_status or "-", c.replayed_status or "-", _num(c.max_position_error, ".4f"),
                     verdict, note))
    lines += _table(rows, right=(0, 2, 3, 6))
    if r.skipped:
        lines.append(f"not re-sent (no request recorded, accepted before the recording): {', '.join(r.skipped)}")
    bad = sum(not c.matches for c in r.compared)
    lines.append(f"{len(r.compared) - bad} of {len(r.compared)} compared goals match"
                 f"; {r.cancels} cancel(s) re-issued; worst send lag {r.max_lag_ms:.1f} ms"
                 + ("" if r.ok else " -> MISMATCH"))
    return "\n".join(lines)


def format_setpoint_replay(r: DummyReplay, hand: str, tolerance: float) -> str:
    """The per-goal table of :func:`replay_setpoints_against_dummy`."""
    lines = [f"hand {hand}: the log has no goal requests (recorded before the commander published them); "
             f"fallback: {r.setpoints} recorded set-points replayed on a dummy HAL, measured positions compared "
             f"at the end of each goal, tolerance {tolerance:g}"]
    rows = [("#", "recorded goal", "recorded", "max |dq|", "match")]
    for k, g in enumerate(r.goals, 1):
        err = g.max_error
        rows.append((str(k), g.goal_id, g.recorded_status or "-", _num(err, ".4f"),
                     "-" if err is None else ("ok" if err <= tolerance else "MISMATCH")))
    lines += _table(rows, right=(0, 3))
    worst = max(r.tracking_rms.values(), default=None)
    lines.append(f"{r.states} dummy states; worst tracking RMS over the run {_num(worst, '.4f')}"
                 + ("" if r.within(tolerance) else " -> MISMATCH"))
    return "\n".join(lines)


def cmd_replay(args: argparse.Namespace) -> int:
    if args.against_dummy:
        if not args.hand:
            raise LogError("--against-dummy needs --hand (and --description unless the hand is a bundled one)")
        result = replay_against_dummy(args.logs, args.hand, args.description or args.hand, speed=args.speed,
                                      obstacle=args.object, tolerance=args.tolerance)
        if isinstance(result, GoalReplay):
            if args.speed != 1.0:
                print("zee replay: --speed is ignored with goal requests: goals replay in real time",
                      file=sys.stderr)
            ok, text = result.ok, format_goal_replay(result)
        else:
            print(f"zee replay: no goal requests of hand {args.hand} in the log (an older log): "
                  "falling back to driving a dummy HAL with the recorded set-points", file=sys.stderr)
            ok, text = result.within(args.tolerance), format_setpoint_replay(result, args.hand, args.tolerance)
        if args.json:
            sys.stdout.buffer.write(msgspec.json.encode(result.to_dict()) + b"\n")
        else:
            print(text)
        return 0 if ok else 1
    files = log_files(args.logs)
    if args.force and not args.live:
        raise LogError("--force only makes sense with --live")
    prefix = None if args.live else args.prefix
    if prefix is not None:
        bus.KeySpace(prefix=prefix)  # a valid key prefix, or a typed error before anything is sent
    stop = bus.StopEvent()
    with bus.stop_on_signals(stop), open_session_from_args(args) as session:
        time.sleep(args.wait)  # let subscribers of the other peers be discovered before the first put
        if args.live and not args.force:
            alive = live_hands(session, recorded_hands(files, args.key))
            if alive:
                print(f"zee replay: refused: the HAL of a recorded hand is alive ({', '.join(alive)}); replaying on "
                      "the live keys would send it the recorded set-points and overwrite its model and catalog. "
                      f"Without --live the log goes out under '{args.prefix}/'; --force replays onto the live "
                      "keys anyway.", file=sys.stderr)
                return 2
        if prefix is not None:
            print(f"zee replay: publishing under '{prefix}/' (e.g. {prefix}/zee/<hand>/state), out of the live key "
                  "space; --live publishes on the recorded keys", file=sys.stderr)
        stats = replay(session, files, speed=args.speed, keys=args.key, include_garbage=args.garbage,
                       restamp=args.restamp, stop=stop, prefix=prefix)
    sys.stdout.buffer.write(msgspec.json.encode(asdict(stats)) + b"\n")
    return 130 if stop.is_set() else 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``record``, ``replay`` and ``log {info,plot,export}`` to a ``zee`` CLI."""
    add_record_command(subparsers)

    p = subparsers.add_parser(
        "replay", help="republish a recorded log on Zenoh (under replay/ unless --live)",
        description="Republish the messages of a log with the recorded pacing (divided by --speed), by default "
        f"under the prefix '{REPLAY_PREFIX}/' (zee/h1/state goes out as {REPLAY_PREFIX}/zee/h1/state), so that a "
        "running stack, its recorder and its clients see none of it. --live publishes on the recorded keys "
        "themselves, and is refused while the HAL of a recorded hand is alive unless --force: the recorded "
        "set-points would reach its motors, and the recorded model and catalog would replace the live ones. "
        "zee messages go out as msgpack, like the services publish them. Prints a JSON summary on stdout.",
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories (parts in order)")
    p.add_argument("--speed", type=non_negative, default=1.0, metavar="X",
                   help="pacing factor: 2 = twice as fast, 0 = as fast as possible (default 1)")
    p.add_argument("--key", action="append", metavar="KEYEXPR",
                   help="replay only keys inside this key expression, e.g. 'zee/*/state' (repeatable)")
    p.add_argument("--garbage", action="store_true", help="also republish payloads recorded as garbage")
    p.add_argument("--restamp", action="store_true", help="shift stamp_ns to the replay time")
    p.add_argument("--wait", type=non_negative, default=1.0, metavar="S",
                   help="seconds to wait for peers before publishing (default 1)")
    p.add_argument("--prefix", default=REPLAY_PREFIX, metavar="PREFIX",
                   help=f"publish every key under PREFIX/ (default {REPLAY_PREFIX})")
    p.add_argument("--live", action="store_true",
                   help="publish on the recorded keys (refused while a recorded hand's HAL is alive)")
    p.add_argument("--force", action="store_true", help="with --live: replay even onto a hand whose HAL is alive")
    g = p.add_argument_group(
        "against the dummy HAL",
        "Start a fresh stack in a private loopback mesh (extractor serving --description as --hand, commander, "
        "services/hal_dummy), re-send the recorded goal requests of that hand in recorded order with their "
        "recorded spacing (a goal preempted in the recording is preempted again; a cancelled one is cancelled "
        "at its recorded result time), and compare each goal's result with the recorded one: same status, "
        "final positions within --tolerance. Prints a per-goal table (or --json); exit code 0 only if every "
        "goal with a recorded result matches, 1 otherwise. Logs recorded before the commander published goal "
        "requests fall back to driving a dummy HAL with the recorded set-points (paced by --speed) and "
        "comparing the measured positions at the end of each goal.")
    g.add_argument("--against-dummy", action="store_true", help="do that instead of republishing")
    g.add_argument("--hand", metavar="ID", help="the recorded hand")
    g.add_argument("--description", metavar="HAND_DESC",
                   help="bundled hand name, or ID=URDF,SRDF (default: --hand as a bundled name)")
    g.add_argument("--object", metavar="SPEC", help="virtual object for the dummy: sphere,R,X,Y,Z or box,...")
    g.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE, metavar="Q",
                   help=f"max |recorded - replayed| final position, rad or m (default {DEFAULT_TOLERANCE:g})")
    g.add_argument("--json", action="store_true", help="print the comparison as JSON instead of a table")
    add_session_arguments(p, prefix=False)  # keys go out exactly as recorded, prefix included
    p.set_defaults(run=cmd_replay)

    p = subparsers.add_parser("log", help="inspect, plot and export recorded logs",
                              description="Inspect, plot and export logs written by 'zee record'.")
    sub = p.add_subparsers(dest="log_command", required=True, metavar="SUBCOMMAND")

    q = sub.add_parser(
        "info", help="channels, counts, rates, time span, seq gaps, latency",
        description="Summarise logs: per channel the type, count, rate, gaps in seq (lost messages), and "
        "the publish-to-record latency. An unfinished file (recorder killed) is reported as TRUNCATED and "
        "read up to its last complete chunk; that is not an error.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories")
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.set_defaults(run=cmd_info)

    q = sub.add_parser(
        "plot", help="PNG of set-point vs measured position per joint, goals shaded",
        description="Plot, for one hand, the set-point and the measured position of every actuated joint "
        "over time, with each goal shaded by outcome (green succeeded, orange cancelled/preempted, red "
        "failed, grey no result) and phase changes of timed actions marked.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories")
    q.add_argument("--hand", required=True, metavar="ID", help="hand id")
    q.add_argument("-o", "--output", metavar="PNG", help="output file (default <log>-<hand>.png)")
    q.add_argument("--width", type=int, default=1600, metavar="PX", help="image width (default 1600)")
    q.add_argument("--height", type=int, default=900, metavar="PX", help="image height (default 900)")
    q.add_argument("--joint", action="append", metavar="NAME", help="plot only these joints (repeatable)")
    q.add_argument("--prefix", default=None, metavar="PREFIX", help="deployment key prefix of the log")
    q.set_defaults(run=cmd_plot)

    q = sub.add_parser(
        "export", help="write one finished JSON log (from msgpack logs, parts, or an unfinished file)",
        description="Convert logs to one finished, indexed MCAP file with JSON messages and inlined JSON "
        "Schemas (opens in Foxglove). Also merges rotated parts and recovers unfinished files.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories")
    q.add_argument("-o", "--output", required=True, metavar="MCAP", help="output file (must not exist)")
    q.set_defaults(run=cmd_export)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m zee.logtools ...`` (the same commands as ``zee record|replay|log``)."""
    parser = argparse.ArgumentParser(prog="zee")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_commands(sub)
    args = parser.parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except ZeeError as e:
        print(f"zee: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
