"""The recorder: every ``zee/**`` message, and every liveliness change, into MCAP files.

Layout of a log
---------------
* One MCAP **channel per key expression**; the topic is the Zenoh key (``zee/h1/state``). The
  message type is chosen from the key (DESIGN §7): ``<hand>/state`` HandState, ``setpoint``
  JointSetpoint, ``goal/<id>/request`` GraspGoal, ``goal/<id>/feedback`` GoalFeedback,
  ``goal/<id>/result`` GoalResult, ``model`` HandInfo, ``catalog`` ActionCatalog. Every typed
  channel carries its schema. Channel metadata: ``zee.key`` (the key), ``zee.type`` (type name,
  empty when the key has no known type), ``zee.seq=true`` when the MCAP ``sequence`` is the
  message's own ``seq`` (mod 2**32).
* **Timestamps**: ``log_time`` is the wall-clock receive time (taken in the Zenoh callback);
  ``publish_time`` is the message's ``stamp_ns`` where it has one, else the Zenoh sample
  timestamp, else the receive time. ``log_time - publish_time`` is the publisher→recorder latency.
* **Garbage**: a payload that does not decode as its key's type is kept as raw bytes on the topic
  ``<key>/@garbage`` (``message_encoding`` ``application/octet-stream``, metadata
  ``zee.garbage=true``, ``zee.expected=<type>``); recording goes on. ``@`` chunks are verbatim in
  Zenoh, so no real key can ever collide with such a topic. Keys without a known type whose
  payload still decodes (JSON or msgpack) are kept schemaless, in the log's format.
* **Liveliness** of ``zee/**/alive/**`` (appear/vanish, including the tokens alive when recording
  starts) goes to the single channel ``zee/@liveliness`` (LivelinessChange messages).
* Latched keys (model, catalog) are recorded even when they were published before the recorder
  started (history of the cached publishers), once per publication, and repeated at the start of
  every rotated file so each file is self-contained.

Storage format: msgpack, with ``zee log export`` to JSON (decision)
------------------------------------------------------------------
A log stores the payloads as they travel on the bus (``message_encoding`` ``msgpack``), each typed
channel with its type's JSON Schema attached (``$ref`` inlined) to document the fields.
``zee log export`` writes a JSON copy (``json`` + inlined ``jsonschema``) that Foxglove opens
directly; it also merges rotated parts and finishes a truncated file. ``zee record --format json``
records that JSON directly, at a lower sustainable rate.

Why, and what was measured (formats, the hot path, faults, memory, rotation): ``docs/recorder.md``.

Crash safety and control-path isolation
---------------------------------------
The Zenoh callback only appends ``(sample, receive time)`` to a bounded deque (overflow is counted
in ``dropped``, never blocks); a writer thread decodes and writes, a chunk thread compresses, and a
chunk is closed and flushed to the OS at least every ``flush_interval_s`` (0.5 s), so ``kill -9``
loses at most that much (plus what was queued). Flushed is not fsync'ed: a power cut may lose what
the OS had not written yet. ``zee record`` also lowers its CPU priority (``--nice``, default 10)
so that on a busy host the scheduler starves the recorder, which buffers, rather than a control
loop. An unfinished file is
readable up to its last complete chunk (:func:`zee.logtools.iter_log`). Files rotate by size
(64 MB by default) or time, and old logs are pruned to a budget (``--split-size``, ``--split-time``,
``--budget``). Control: queryables ``zee/@recorder/start`` (optional ``name``),
``zee/@recorder/stop`` and ``zee/@recorder/status`` answer a :class:`RecorderStatus`.

Queries (``rpc/*``) are not samples and are not recorded: seeing them would take a queryable of
the recorder's own on every rpc key, which changes query routing (completeness, consolidation,
the querier waits for the recorder's final reply) on the control path. What was asked is on the
bus anyway: the commander publishes every accepted goal's request (a GraspGoal) on
``goal/<id>/request`` right after accepting it, so a log holds each goal's request, set-points,
feedback and result (:func:`zee.logtools.recorded_goals`), and ``zee replay --against-dummy``
re-sends the requests to a fresh stack. Cancel requests are not published; a cancelled goal's
result tells when it was cancelled. Logs recorded before requests were published hold only
set-points, feedback and results.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import itertools
import json
import logging
import math
import os
import queue
import re
import socket
import struct
import sys
import threading
import time
import zlib
from array import array
from collections import defaultdict, deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from typing import Any, BinaryIO, Literal, NamedTuple

import lz4.frame
import msgspec
import zenoh
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from schemas.catalog import ActionCatalog
from schemas.export import schema as export_schema
from schemas.hand import HandInfo
from schemas.messages import (
    ErrorCode,
    GoalFeedback,
    GoalResult,
    GraspGoal,
    HandState,
    JointSetpoint,
)
from schemas.recorder import Empty, LivelinessChange, RecorderStatus, RecordRequest
from zee import bus
from zee.cliargs import (  # the session options are every command's; re-exported for zee.logtools
    add_session_arguments,
    key_space_from_args,
    non_negative,
    open_session_from_args,
    positive,
    session_config_from_args,
)
from zee.keys import CATALOG, LIVELINESS_CHUNK, MODEL, KeySpace, message_type

__all__ = [
    "GARBAGE_SUFFIX",
    "LIVELINESS_CHUNK",
    "LIVELINESS_TOPIC",
    "MESSAGE_TYPES_BY_NAME",
    "RAW_ENCODING",
    "Empty",
    "LivelinessChange",
    "LogWriter",
    "McapWriter",
    "RecordRequest",
    "Recorder",
    "RecorderStatus",
    "WriterOptions",
    "add_commands",
    "add_session_arguments",
    "cmd_record",
    "default_file_name",
    "inline_refs",
    "json_schema",
    "key_space_from_args",
    "main",
    "message_type",
    "recorder_key",
    "recording",
    "session_config_from_args",
]

log = logging.getLogger("zee.recorder")

MCAP_MAGIC = b"\x89MCAP0\r\n"
GARBAGE_SUFFIX = "/@garbage"
LIVELINESS_TOPIC = KeySpace().liveliness_topic
RAW_ENCODING = "application/octet-stream"
PROFILE = "zee"
FORMAT_VERSION = "1"

StoreFormat = Literal["json", "msgpack"]
Compression = Literal["zstd", "lz4", "none"]

# =========================================================================== key -> type, schemas

MESSAGE_TYPES_BY_NAME: dict[str, type[msgspec.Struct]] = {
    t.__name__: t
    for t in (HandState, JointSetpoint, GraspGoal, GoalFeedback, GoalResult, HandInfo, ActionCatalog,
              LivelinessChange)
}
_SEQ_TYPES = (HandState, JointSetpoint)
_STAMP_TYPES = (HandState, JointSetpoint, GoalFeedback, GoalResult)
_LATCHED_TYPES = (HandInfo, ActionCatalog)


def recorder_key(space: KeySpace, what: str) -> str:
    """``zee/@recorder/<what>`` under ``space`` (:meth:`zee.keys.KeySpace.recorder`)."""
    return space.recorder(what)


def inline_refs(schema: Mapping[str, Any]) -> dict[str, Any]:
    """Replace every ``$ref`` to ``#/$defs/...`` by the definition itself (Foxglove has no ``$ref``),
    and drop discriminator mappings, which would point into the removed ``$defs``.

    A recursive type cannot be inlined; it raises ValueError rather than looping.
    """
    defs: Mapping[str, Any] = schema.get("$defs", {})

    def walk(node: Any, seen: tuple[str, ...]) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str):
                name = ref.rsplit("/", 1)[-1]
                if name in seen:
                    raise ValueError(f"recursive schema through {name}")
                merged = {k: v for k, v in node.items() if k != "$ref"}
                return {**walk(defs[name], (*seen, name)), **walk(merged, seen)}
            out = {k: walk(v, seen) for k, v in node.items() if k != "$defs"}
            disc = out.get("discriminator")
            if isinstance(disc, dict) and "mapping" in disc:
                # OpenAPI's mapping points into $defs, which no longer exist; the tag field still tells.
                out["discriminator"] = {k: v for k, v in disc.items() if k != "mapping"}
            return out
        if isinstance(node, list):
            return [walk(v, seen) for v in node]
        return node

    out: dict[str, Any] = walk(dict(schema), ())
    return out


@cache
def json_schema(msg_type: type) -> bytes:
    """The inlined JSON Schema of ``msg_type`` as stored in MCAP schema records."""
    return json.dumps(inline_refs(export_schema(msg_type)), separators=(",", ":")).encode()


# =========================================================================== MCAP writer

_MSG_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MSG_FIXED = 22  # bytes of a Message record's content before its data
_INDEX_HEADER = struct.Struct("<BQHI")  # opcode, record length, channel, byte length of the (time, offset) pairs


class _ChunkJob(NamedTuple):
    raw: bytes  # the chunk's records, uncompressed
    start: int
    end: int
    messages: int
    index: dict[int, array[int]]  # channel -> flat (log time, offset) pairs


def _swapped(values: array[int]) -> bytes:
    """Little-endian bytes of ``values`` on a big-endian machine."""
    copy = array(values.typecode, values)
    copy.byteswap()
    return copy.tobytes()


class McapWriter:
    """A chunked, indexed MCAP writer whose per-message path is a struct pack and a few appends.

    Records other than messages are built with the ``mcap`` package's record classes. Schemas and
    channels go into the chunk being filled (so a reader of a truncated file meets them before
    their messages) and are repeated in the summary. :meth:`flush` closes the current chunk and
    hands it to the OS; :meth:`finish` writes the summary and the footer. Not thread-safe.

    With ``background`` (the default) a full chunk is compressed and written by a thread of its own
    while the caller goes on filling the next one: compression releases the GIL, so on a second core
    it costs the caller nothing (at most two chunks wait; a third blocks the caller). A failed write
    is raised by the next call that closes a chunk, :meth:`flush` or :meth:`finish`.
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        compression: Compression = "zstd",
        chunk_size: int = 256 * 1024,
        zstd_level: int = 3,
        profile: str = PROFILE,
        library: str = "zee",
        background: bool = True,
    ) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"unknown compression {compression!r}")
        self._stream = stream
        self._compression = compression
        self._chunk_limit = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = defaultdict(int)
        self.message_count = 0
        self.failed_messages = 0  # messages of chunks whose write failed
        self.start_time = 0
        self.end_time = 0
        self._finished = False
        self._error: BaseException | None = None  # the first failed write of the background thread
        self._reset_chunk()
        stream.write(MCAP_MAGIC)
        self._offset = len(MCAP_MAGIC)
        self._write_record(Header(profile=profile, library=library))
        self._jobs: queue.Queue[_ChunkJob | None] | None = None
        self._worker: threading.Thread | None = None
        if background:
            self._jobs = queue.Queue(maxsize=2)
            self._worker = threading.Thread(target=self._work, args=(self._jobs,), name="zee-mcap-chunks",
                                            daemon=True)
            self._worker.start()

    # ------------------------------------------------------------------ records

    def _reset_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._index: dict[int, array[int]] = {}  # channel -> flat (log time, offset) pairs of its messages

    def _write_record(self, record: Any) -> int:
        """Write one record outside any chunk; returns its offset."""
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self._offset
        self._stream.write(data)
        self._offset += len(data)
        return offset

    def _chunk_record(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._parts.append(data)
        self._chunk_bytes += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._chunk_record(schema)
        return schema.id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: Mapping[str, str]) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels.append(channel)
        self._chunk_record(channel)
        return channel.id

    def add_message(self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> None:
        """Append one message (the hot path: no record objects, no per-message allocation but the header)."""
        offset = self._chunk_bytes
        entries = self._index.get(channel_id)
        if entries is None:
            entries = self._index[channel_id] = array("Q")
        entries.append(log_time)
        entries.append(offset)
        self._parts.append(_MSG_HEADER.pack(Opcode.MESSAGE, _MSG_FIXED + len(data), channel_id, sequence, log_time,
                                            publish_time))
        self._parts.append(data)
        self._chunk_bytes = offset + 9 + _MSG_FIXED + len(data)
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        self._channel_counts[channel_id] += 1
        if self._chunk_bytes >= self._chunk_limit:
            self._close_chunk()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._close_chunk()  # metadata lives outside chunks; keep file order = time order
        self._sync()
        record = Metadata(name=name, metadata=dict(data))
        offset = self._write_record(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._offset - offset, name=name))

    def _close_chunk(self) -> None:
        if self._chunk_messages == 0:
            return  # schema/channel records only: they ride along with the next messages
        job = _ChunkJob(b"".join(self._parts), self._chunk_start, self._chunk_end, self._chunk_messages, self._index)
        # Reset before writing, also when the write fails (a full disk): a chunk kept after a failure would grow
        # with every later message and be recompressed whole at each attempt.
        self._reset_chunk()
        if self.message_count == 0:
            self.start_time, self.end_time = job.start, job.end
        else:
            self.start_time = min(self.start_time, job.start)
            self.end_time = max(self.end_time, job.end)
        self.message_count += job.messages
        if self._jobs is None:
            self._write_chunk(job)
            return
        if self._error is not None:
            self._lost(job)
            raise self._error
        self._jobs.put(job)  # blocks while two chunks wait: compression or the disk sets the pace

    def _work(self, jobs: queue.Queue[_ChunkJob | None]) -> None:
        """The background thread: compress and write chunks in order; after a failure, only count what is lost."""
        while True:
            job = jobs.get()
            try:
                if job is None:
                    return
                if self._error is None:
                    self._write_chunk(job)
                else:
                    self._lost(job)
            except BaseException as e:
                self._error = e
            finally:
                jobs.task_done()

    def _lost(self, job: _ChunkJob) -> None:
        self.failed_messages += job.messages
        self.message_count -= job.messages

    def _raise_failure(self) -> None:
        if self._error is not None:
            raise self._error

    def _sync(self) -> None:
        """Wait until every closed chunk is written; raise the failure of one that was not."""
        if self._jobs is not None:
            self._jobs.join()
        self._raise_failure()

    def _write_chunk(self, job: _ChunkJob) -> None:
        try:
            raw = job.raw
            if self._compression == "zstd":
                packed, name = self._zstd.compress(raw), "zstd"
            elif self._compression == "lz4":
                packed, name = lz4.frame.compress(raw), "lz4"
            else:
                packed, name = raw, ""
            chunk = Chunk(
                message_start_time=job.start,
                message_end_time=job.end,
                uncompressed_size=len(raw),
                uncompressed_crc=zlib.crc32(raw),
                compression=name,
                data=packed,
            )
            chunk_offset = self._write_record(chunk)
            chunk_length = self._offset - chunk_offset
            index_start = offset = self._offset
            index_offsets: dict[int, int] = {}
            records: list[bytes] = []
            for channel_id, entries in job.index.items():  # Message Index records, packed in C
                pairs = entries.tobytes() if sys.byteorder == "little" else _swapped(entries)
                index_offsets[channel_id] = offset
                records.append(_INDEX_HEADER.pack(Opcode.MESSAGE_INDEX, 6 + len(pairs), channel_id, len(pairs)) + pairs)
                offset += len(records[-1])
            data = b"".join(records)
            self._stream.write(data)
            self._offset += len(data)
        except BaseException:
            self._lost(job)
            raise
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=job.start,
                message_end_time=job.end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=self._offset - index_start,
                compression=name,
                compressed_size=len(packed),
                uncompressed_size=len(raw),
            )
        )

    def abort(self) -> None:
        """Stop the background thread without writing anything more (after a failure; idempotent)."""
        jobs, self._jobs = self._jobs, None
        if jobs is not None and self._worker is not None:
            self._error = self._error or RuntimeError("aborted")
            with contextlib.suppress(queue.Full):
                jobs.put(None, timeout=1.0)

    # ------------------------------------------------------------------ lifecycle

    def tell(self) -> int:
        """Bytes written so far plus the (uncompressed) chunk being filled."""
        return self._offset + self._chunk_bytes

    def flush(self) -> None:
        """Close the chunk being filled and hand everything to the OS (readable after a crash)."""
        self._close_chunk()
        self._sync()
        self._stream.flush()

    def finish(self) -> None:
        """Write the last chunk, the summary (schemas, channels, statistics, indexes) and the footer."""
        if self._finished:
            return
        self._finished = True
        pending = self._parts if self._chunk_messages == 0 else []
        self._close_chunk()
        self._sync()
        if self._jobs is not None:
            self._jobs.put(None)
            self._jobs = None
        for data in pending:  # schemas/channels that never got a message: keep them in the data section
            self._stream.write(data)
            self._offset += len(data)
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._offset
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: Sequence[Any]) -> None:
            if not records:
                return  # an empty group's SummaryOffset is legal but linted by tools
            start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=builder.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        stats = Statistics(
            message_count=self.message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self.start_time,
            message_end_time=self.end_time,
            channel_message_counts=dict(self._channel_counts),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        # The footer's CRC covers the summary and the footer fields before the CRC itself.
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._stream.write(summary)
        self._offset += len(summary)
        self._write_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                  summary_crc=crc))
        self._stream.write(MCAP_MAGIC)
        self._offset += len(MCAP_MAGIC)
        self._stream.flush()


# =========================================================================== the core: samples -> files


@dataclass(frozen=True)
class WriterOptions:
    """How logs are written. Sizes in bytes, times in seconds; None disables a rotation trigger."""

    store: StoreFormat = "msgpack"
    compression: Compression = "zstd"
    zstd_level: int = 3
    chunk_size: int = 256 * 1024
    flush_interval_s: float = 0.5
    split_bytes: int | None = None
    split_seconds: float | None = None
    budget_bytes: int | None = None  # prune the oldest logs of the directory beyond this total (see prune_logs)
    max_keys: int = 10_000  # samples on keys beyond this many are dropped (counted): memory stays bounded

    def __post_init__(self) -> None:
        if self.store not in ("json", "msgpack"):
            raise ValueError(f"store must be json or msgpack, not {self.store!r}")
        if self.chunk_size < 1024:
            raise ValueError("chunk_size must be at least 1 KiB")
        if not 1 <= self.zstd_level <= 19:
            raise ValueError("zstd_level must be 1..19")
        if not self.flush_interval_s > 0:
            raise ValueError("flush_interval_s must be > 0")
        if self.split_bytes is not None and self.split_bytes < 64 * 1024:
            raise ValueError("split_bytes must be at least 64 KiB")
        if self.split_seconds is not None and not self.split_seconds > 0:
            raise ValueError("split_seconds must be > 0")
        if self.budget_bytes is not None and self.budget_bytes < 1 << 20:
            raise ValueError("budget_bytes must be at least 1 MiB")
        if self.max_keys < 1:
            raise ValueError("max_keys must be at least 1")


class _Route:
    """What the writer knows about one key; ``channel`` is the id in the current file (0: none yet)."""

    __slots__ = (
        "channel",
        "garbage_channel",
        "has_seq",
        "has_stamp",
        "json_decoder",
        "key",
        "latched",
        "msgpack_decoder",
        "type",
    )

    def __init__(self, key: str, msg_type: type[msgspec.Struct] | None) -> None:
        self.key = key
        self.type = msg_type
        self.channel = 0
        self.garbage_channel = 0
        self.has_seq = msg_type in _SEQ_TYPES
        self.has_stamp = msg_type in _STAMP_TYPES
        self.latched = msg_type in _LATCHED_TYPES
        self.msgpack_decoder: Any = msgspec.msgpack.Decoder(msg_type) if msg_type else msgspec.msgpack.Decoder()
        self.json_decoder: Any = msgspec.json.Decoder(msg_type) if msg_type else msgspec.json.Decoder()


Outcome = Literal["ok", "garbage", "untyped", "dropped"]

# The names the recorder gives its logs (default_file_name, _free_path, rotated parts): the files pruning may delete.
_OWN_LOG_NAME = re.compile(r"zee-\d{8}-\d{6}(-\d+)?(_\d{3,})?\.mcap")


def prune_logs(directory: Path, budget_bytes: int, current: Path, own: Sequence[Path] = ()) -> list[Path]:
    """Delete the oldest (by modification time) logs of ``directory`` until they total at most ``budget_bytes``;
    returns the deleted files. Counted and deletable: the files named as the recorder names them
    (``zee-YYYYmmdd-HHMMSS*.mcap``) and the files of ``own`` (parts this recorder wrote under another name);
    ``current``, the file being written, counts but is never deleted. Other files are left alone.
    """
    current = current.resolve()
    mine = {p.resolve() for p in own} | {current}
    logs: list[tuple[float, Path, int]] = []
    for p in directory.glob("*.mcap"):
        if not (_OWN_LOG_NAME.fullmatch(p.name) or p.resolve() in mine):
            continue
        try:
            st = p.stat()
        except OSError:
            continue  # deleted meanwhile
        logs.append((st.st_mtime, p, st.st_size))
    total = sum(size for _, _, size in logs)
    deleted: list[Path] = []
    for _, p, size in sorted(logs):
        if total <= budget_bytes:
            break
        if p.resolve() == current:
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            deleted.append(p)
        total -= size
    return deleted


class LogWriter:
    """Turns received samples into MCAP files: routing, validation, garbage, rotation. No Zenoh, no threads.

    ``path`` is the first file; rotated parts are ``<stem>_001.mcap``, ``<stem>_002.mcap``, ... next
    to it. ``clock`` (monotonic seconds) drives flushing and time rotation, so tests control it.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        space: bus.KeySpace | None = None,
        options: WriterOptions | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.first_path = Path(path)
        self.space = space or bus.KeySpace()
        self.options = options or WriterOptions()
        self.clock = clock
        self.liveliness_topic = self.space.liveliness_topic
        encoder = msgspec.json.Encoder() if self.options.store == "json" else msgspec.msgpack.Encoder()
        self._encode = encoder.encode
        self._routes: dict[str, _Route] = {}
        self._liveliness = _Route(self.liveliness_topic, LivelinessChange)
        self._latched: dict[str, tuple[int, int, bytes]] = {}  # key -> (log time, publish time, stored data)
        self._last_seq: dict[str, int] = {}
        self.files: list[Path] = []
        self.messages = 0
        self.garbage = 0
        self.untyped = 0
        self.lost = 0
        self.restarts = 0
        self.dropped_keys = 0  # samples on new keys beyond options.max_keys
        self.pruned: list[Path] = []  # old logs deleted to stay within options.budget_bytes
        self.bytes_closed = 0  # size of the finished parts
        self.last_garbage: str | None = None
        self._mcap: McapWriter | None = None
        self._stream: BinaryIO | None = None
        self._schema_ids: dict[str, int] = {}
        self._open(self.first_path)
        self.prune()

    # ------------------------------------------------------------------ files

    def _part_path(self, part: int) -> Path:
        if part == 0:
            return self.first_path
        return self.first_path.with_name(f"{self.first_path.stem}_{part:03d}{self.first_path.suffix}")

    def _open(self, path: Path) -> None:
        if path.exists():
            raise FileExistsError(f"{path} exists; the recorder never overwrites a log")
        path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(path, "xb")  # noqa: SIM115 - closed in _close_file
        self._mcap = McapWriter(self._stream, compression=self.options.compression,
                                chunk_size=self.options.chunk_size, zstd_level=self.options.zstd_level)
        self.files.append(path)
        self._schema_ids = {}
        for route in self._routes.values():
            route.channel = route.garbage_channel = 0
        self._liveliness.channel = 0
        now = self.clock()
        self._opened_at = now
        self._last_flush = now
        self._mcap.add_metadata("zee", {
            "format_version": FORMAT_VERSION,
            "store": self.options.store,
            "key_base": self.space.base,
            "part": str(len(self.files) - 1),
            "previous": self.files[-2].name if len(self.files) > 1 else "",
            "started_ns": str(time.time_ns()),
            "host": socket.gethostname(),
        })
        # A rotated part must make sense alone: repeat the last model/catalog of every hand.
        for key, (log_time, publish_time, data) in self._latched.items():
            route = self._routes[key]
            self._mcap.add_message(self._channel(route), 0, log_time, publish_time, data)
        self._stream.flush()  # the file is recognisable as MCAP (magic, header) from the start

    def _close_file(self) -> None:
        if self._mcap is None or self._stream is None:
            return
        mcap, stream = self._mcap, self._stream
        self._mcap = self._stream = None  # closed even when finishing fails: nothing is written after an error
        try:
            mcap.finish()
            self.bytes_closed += mcap.tell()
        finally:
            mcap.abort()
            stream.close()

    def abandon(self) -> None:
        """Close the current file without finishing it, ignoring errors (after a failed write the file is readable
        up to its last complete chunk; a summary written now would not match it)."""
        mcap, stream, self._mcap, self._stream = self._mcap, self._stream, None, None
        if mcap is not None:
            mcap.abort()
        if stream is not None:
            with contextlib.suppress(OSError):
                stream.close()

    def rotate(self) -> Path:
        """Finish the current file and continue in the next part; returns the new file."""
        self._close_file()
        part = len(self.files)
        while self._part_path(part).exists():  # left by an older recording of the same name: never overwritten
            part += 1
        self._open(self._part_path(part))
        self.prune()
        return self.files[-1]

    def prune(self) -> list[Path]:
        """Apply ``options.budget_bytes`` to the directory of the logs (:func:`prune_logs`)."""
        budget = self.options.budget_bytes
        if budget is None:
            return []
        deleted = prune_logs(self.path.parent, budget, self.path, self.files)
        if deleted:
            self.pruned += deleted
            log.info("deleted %s: logs beyond the %d MB budget", ", ".join(p.name for p in deleted), budget // 10**6)
        return deleted

    @property
    def path(self) -> Path:
        """The file being written (the last one after :meth:`close`)."""
        return self.files[-1]

    @property
    def bytes(self) -> int:
        mcap = self._mcap  # read once: the writer thread may close it meanwhile
        return self.bytes_closed + (mcap.tell() if mcap else 0)

    @property
    def channels(self) -> int:
        """Channels of the current file."""
        routes = [*self._routes.values(), self._liveliness]
        return sum(bool(r.channel) + bool(r.garbage_channel) for r in routes)

    # ------------------------------------------------------------------ channels

    def _schema(self, msg_type: type) -> int:
        name = msg_type.__name__
        sid = self._schema_ids.get(name)
        if sid is None:
            assert self._mcap is not None
            # Also for msgpack logs: MCAP has no msgpack schema language, and the JSON Schema
            # describes the same fields.
            sid = self._mcap.add_schema(name, "jsonschema", json_schema(msg_type))
            self._schema_ids[name] = sid
        return sid

    def _channel(self, route: _Route) -> int:
        if route.channel:
            return route.channel
        assert self._mcap is not None
        name = route.type.__name__ if route.type else ""
        metadata = {"zee.key": route.key, "zee.type": name}
        if route.has_seq:
            metadata["zee.seq"] = "true"
        schema_id = self._schema(route.type) if route.type else 0
        route.channel = self._mcap.add_channel(route.key, self.options.store, schema_id, metadata)
        return route.channel

    def _garbage_channel(self, route: _Route) -> int:
        if not route.garbage_channel:
            assert self._mcap is not None
            metadata = {"zee.key": route.key, "zee.garbage": "true",
                        "zee.expected": route.type.__name__ if route.type else ""}
            route.garbage_channel = self._mcap.add_channel(route.key + GARBAGE_SUFFIX, RAW_ENCODING, 0, metadata)
        return route.garbage_channel

    @property
    def routes(self) -> Mapping[str, _Route]:
        """Routes by key, for lookups on the hot path (:meth:`route` creates missing ones)."""
        return self._routes

    def route(self, key: str) -> _Route | None:
        """The route of ``key``, created on first use; None once ``options.max_keys`` keys are known."""
        route = self._routes.get(key)
        if route is None:
            if len(self._routes) >= self.options.max_keys:
                return None
            route = self._routes[key] = _Route(key, message_type(key, self.space))
        return route

    # ------------------------------------------------------------------ writing

    def write_sample(
        self, key: str, data: bytes, fmt: bus.WireFormat, recv_ns: int, source_ns: int | None = None
    ) -> Outcome:
        """Record one sample received at ``recv_ns`` (wall clock). Never raises on bad payloads."""
        route = self._routes.get(key) or self.route(key)
        if route is None:
            self.dropped_keys += 1
            return "dropped"
        return self.write_routed(route, data, fmt, recv_ns, source_ns)

    def write_routed(
        self, route: _Route, data: bytes, fmt: bus.WireFormat, recv_ns: int, source_ns: int | None = None
    ) -> Outcome:
        """:meth:`write_sample` for a caller that already holds ``route(key)`` (the recorder's hot path)."""
        mcap = self._mcap
        if mcap is None:
            raise RuntimeError("the log is closed")
        key = route.key
        try:
            msg = route.json_decoder.decode(data) if fmt == "json" else route.msgpack_decoder.decode(data)
        except Exception as e:  # DecodeError, ValidationError, or anything a __post_init__ raises
            self.garbage += 1
            self.messages += 1
            self.last_garbage = f"{key}: {e}"
            mcap.add_message(self._garbage_channel(route), self.garbage & 0xFFFFFFFF, recv_ns,
                             source_ns or recv_ns, data)
            return "garbage"
        if route.type is None:
            # Some extension's key: keep it readable (schemaless) without claiming a type.
            out = data if fmt == self.options.store else self._encode(msg)
            self.untyped += 1
            self.messages += 1
            mcap.add_message(self._channel(route), self.untyped & 0xFFFFFFFF, recv_ns, source_ns or recv_ns, out)
            return "untyped"
        out = data if fmt == self.options.store else self._encode(msg)
        publish_ns = msg.stamp_ns if route.has_stamp else (source_ns or recv_ns)
        if route.has_seq:
            seq = msg.seq
            last = self._last_seq.get(key)
            if last is not None:
                if seq > last + 1:
                    self.lost += seq - last - 1
                elif seq <= last:
                    self.restarts += 1  # a restarted publisher (seq from 0) or a reordered sample
            self._last_seq[key] = seq
            sequence = seq & 0xFFFFFFFF
        else:
            sequence = self.messages & 0xFFFFFFFF
        if route.latched:
            self._latched[key] = (recv_ns, publish_ns, out)
        self.messages += 1
        mcap.add_message(route.channel or self._channel(route), sequence, recv_ns, publish_ns, out)
        return "ok"

    def write_liveliness(self, key: str, alive: bool, recv_ns: int) -> None:
        """Record that the liveliness token ``key`` appeared (``alive``) or vanished."""
        if self._mcap is None:
            raise RuntimeError("the log is closed")
        hand, service = self.space.alive_service(key)
        change = LivelinessChange(key=key, alive=alive, hand=hand, service=service)
        self.messages += 1
        self._mcap.add_message(self._channel(self._liveliness), self.messages & 0xFFFFFFFF, recv_ns, recv_ns,
                               self._encode(change))

    def tick(self) -> None:
        """Flush and rotate when due; call it often (every writer-loop pass)."""
        mcap = self._mcap
        if mcap is None:
            return
        now = self.clock()
        opts = self.options
        if (opts.split_bytes is not None and mcap.tell() >= opts.split_bytes) or (
            opts.split_seconds is not None and now - self._opened_at >= opts.split_seconds
        ):
            self.rotate()
            return
        if now - self._last_flush >= opts.flush_interval_s:
            mcap.flush()
            self._last_flush = now

    def flush(self) -> None:
        if self._mcap is not None:
            self._mcap.flush()
            self._last_flush = self.clock()

    def close(self) -> list[Path]:
        """Finish the current file; returns every file written."""
        self._close_file()
        return list(self.files)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# =========================================================================== the Zenoh service

_SAMPLE, _LATCHED, _LIVELINESS = 0, 1, 2
DEFAULT_QUEUE = 1 << 17  # samples between Zenoh and the writer: about 1 s at 100 000 msg/s
DEFAULT_QUEUE_BYTES = 64 << 20  # memory of the samples between Zenoh and the writer: payloads + bookkeeping
QUEUE_ITEM_BYTES = 600  # bookkeeping of one queued sample besides its payload (measured: ~550 B, zenoh 1.10)
DEFAULT_SPLIT_MB = 64.0  # `zee record` (and so `zee up`) rotates files at this size ...
DEFAULT_BUDGET_MB = 2000.0  # ... and keeps its logs within this total
# How long stop() keeps writing what is queued, then how long it waits for the file to be finished: a signal ends
# the process within 2 s whatever the state (what is still queued is dropped and counted).
DRAIN_S = 0.6
FINISH_S = 0.4
_MSGPACK = bus.MSGPACK
_JSON = bus.JSON


def _source_ns(sample: zenoh.Sample) -> int | None:
    ts = sample.timestamp
    return ts.get_time_as_ntp64().as_nanos() if ts is not None else None


def default_file_name(now: datetime | None = None) -> str:
    """``zee-YYYYmmdd-HHMMSS.mcap`` in UTC."""
    return f"zee-{(now or datetime.now(UTC)).strftime('%Y%m%d-%H%M%S')}.mcap"


def _free_path(path: Path) -> Path:
    """``path``, or ``<stem>-2``, ``-3``, ... if taken (a log is never overwritten)."""
    if not path.exists():
        return path
    for n in itertools.count(2):
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        if not candidate.exists():
            return candidate
    raise AssertionError("unreachable")


class Recorder:
    """Records ``<base>/**`` samples and ``<base>/**/alive/**`` liveliness to MCAP while started.

    ``output`` is a directory (files named by start time) or a ``.mcap`` file for the first
    recording (later ones go next to it, named by start time). The queryables
    ``<base>/@recorder/start|stop|status`` exist for the recorder's whole life.

    Memory is bounded: at most ``queue_size`` samples and ``queue_bytes`` bytes (payloads plus
    :data:`QUEUE_ITEM_BYTES` each) wait for the writer (beyond, samples are dropped and counted in
    ``dropped``), chunks are cut at
    ``options.chunk_size`` and reset even when their write fails, and at most ``options.max_keys``
    keys are recorded. A failed write (a full disk, a vanished directory) ends the recording by
    itself: the subscriptions are undeclared, the file is left readable up to its last complete
    chunk, and :meth:`status` says why in ``stopped_reason``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        output: str | Path,
        *,
        space: bus.KeySpace | None = None,
        options: WriterOptions | None = None,
        queue_size: int = DEFAULT_QUEUE,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        keys: Sequence[str] | None = None,
    ) -> None:
        if queue_size < 1 or queue_bytes < 1:
            raise ValueError("queue_size and queue_bytes must be at least 1")
        self.session = session
        self.space = space or bus.KeySpace.from_env()
        self.options = options or WriterOptions()
        self.queue_size = queue_size
        self.queue_bytes = queue_bytes
        self.keys = list(keys) if keys else [self.space.all]
        output = Path(output)
        if output.suffix == ".mcap":
            self.directory, self._first_name = output.parent, output.name
        else:
            self.directory, self._first_name = output, None
        self._lock = threading.RLock()
        self._queue: deque[tuple[int, zenoh.Sample, int, int]] = deque()  # (tag, sample, receive ns, queued bytes)
        self._queued_bytes = 0
        self.dropped = 0
        # Taken by every callback for a few statements: bytes accounting, and receive stamps in queue order (so a
        # log's times never go backwards, whichever Zenoh thread delivered a sample).
        self._queue_lock = threading.Lock()
        self._subs_lock = threading.Lock()  # the subscriptions are undeclared by stop() or by a failing writer
        self._declared: list[Any] = []
        self._keys = bus.KeyCache(session)  # every key recorded, declared by the writer thread
        self._writer: LogWriter | None = None
        self._last: LogWriter | None = None
        self._thread: threading.Thread | None = None
        self._draining = threading.Event()
        self._drain_until = math.inf  # monotonic time after which stop() drops what is still queued
        self._started_ns: int | None = None
        self.queue_max = 0
        self.errors = 0
        self.last_error: str | None = None
        self.stopped_reason: str | None = None
        self.deletes = 0
        self._warn = bus.LogThrottle(log)
        self._recent: dict[str, deque[str]] = defaultdict(lambda: deque(maxlen=16))
        self._queryables = [
            bus.declare_rpc(session, recorder_key(self.space, "start"), RecordRequest, self._rpc_start),
            bus.declare_rpc(session, recorder_key(self.space, "stop"), Empty, lambda _r, _q: self.stop()),
            bus.declare_rpc(session, recorder_key(self.space, "status"), Empty, lambda _r, _q: self.status()),
        ]

    # ------------------------------------------------------------------ Zenoh callbacks: enqueue only

    def _enqueue(self, tag: int) -> Callable[[zenoh.Sample], None]:
        queue = self._queue
        limit, byte_limit = self.queue_size, self.queue_bytes
        lock = self._queue_lock
        now = time.time_ns

        def callback(sample: zenoh.Sample) -> None:
            # Runs on a Zenoh thread: stamp, enqueue, return. Never blocks on the writer, never raises.
            size = len(sample.payload) + QUEUE_ITEM_BYTES
            with lock:
                if len(queue) >= limit or self._queued_bytes + size > byte_limit:
                    self.dropped += 1
                    return
                self._queued_bytes += size
                queue.append((tag, sample, now(), size))

        return callback

    def _discard_queue(self) -> None:
        """Drop what is queued (counted in ``dropped``)."""
        with self._queue_lock:
            self.dropped += len(self._queue)
            self._queue.clear()
            self._queued_bytes = 0

    def _undeclare_subscribers(self) -> None:
        with self._subs_lock:
            declared, self._declared = self._declared, []
        for item in declared:
            try:
                item.undeclare()
            except Exception:
                log.exception("undeclare failed")

    # ------------------------------------------------------------------ control

    @property
    def recording(self) -> bool:
        return self._writer is not None and self.stopped_reason is None

    def _rpc_start(self, request: RecordRequest, _query: zenoh.Query) -> RecorderStatus:
        try:
            return self.start(request.name)
        except FileExistsError as e:
            raise bus.RpcError(ErrorCode.EXISTS, str(e)) from None

    def start(self, name: str | None = None) -> RecorderStatus:
        """Start a new recording (``name``: file stem in the recorder's directory). Idempotent
        while recording with no name; a name while recording raises :class:`bus.RpcError` ``exists``."""
        with self._lock:
            if self._writer is not None and self.stopped_reason is not None:
                self.stop()  # the last recording ended by itself (a write failed): this is a fresh one
            if self._writer is not None:
                if name is None:
                    return self.status()
                raise bus.RpcError(ErrorCode.EXISTS, f"already recording to {self._writer.path}")
            if name is not None:
                path = self.directory / f"{bus.validate_chunk(name, 'log name')}.mcap"
                if path.exists():
                    raise FileExistsError(f"{path} exists")
            elif self._first_name is not None:
                path, self._first_name = _free_path(self.directory / self._first_name), None
            else:
                path = _free_path(self.directory / default_file_name())
            self._writer = LogWriter(path, space=self.space, options=self.options)
            self._discard_queue()
            self.dropped = 0
            self.queue_max = 0
            self.stopped_reason = None
            self._draining.clear()
            self._drain_until = math.inf
            self._started_ns = time.time_ns()
            self._thread = threading.Thread(target=self._drain, args=(self._writer,), name="zee-recorder-writer",
                                            daemon=True)
            self._thread.start()
            try:
                self._subscribe()
            except Exception:
                self.stop()  # no half-started recording: finish the (empty) file, end the thread
                raise
            log.info("recording %s to %s", ", ".join(self.keys), path)
            return self.status()

    def _subscribe(self) -> None:
        session = self.session
        declared = [session.declare_subscriber(k, self._enqueue(_SAMPLE)) for k in self.keys]
        # Cached (latched) publishers: their history reaches a recorder that starts late.
        for suffix in (MODEL, CATALOG):
            key = self.space.all_hands(suffix)
            if any(zenoh.KeyExpr(k).intersects(key) for k in self.keys):
                declared.append(bus.declare_latched_subscriber(session, key, self._enqueue(_LATCHED)))
        declared.append(
            session.liveliness().declare_subscriber(self.space.any_alive, self._enqueue(_LIVELINESS), history=True)
        )
        with self._subs_lock:
            self._declared = declared

    def stop(self, drain_s: float = DRAIN_S) -> RecorderStatus:
        """Stop recording: undeclare, write what is queued (for at most ``drain_s``: the rest is dropped and
        counted), finish the file. Idempotent. Returns within about ``drain_s`` plus the time to finish the file."""
        with self._lock:
            writer = self._writer
            if writer is None:
                return self.status()
            t0 = time.monotonic()
            self._undeclare_subscribers()
            self._drain_until = time.monotonic() + drain_s
            self._draining.set()
            if self._thread is not None:
                self._thread.join(drain_s + FINISH_S)
                if self._thread.is_alive():  # a write that takes too long (a stuck disk, a slow level): give up on it
                    self.errors += 1
                    self.last_error = f"the writer did not finish {writer.path} within {drain_s + FINISH_S:g} s"
                    log.error("%s; leaving it unfinished (readable up to its last complete chunk)", self.last_error)
                self._thread = None
            self._discard_queue()
            self._keys.close()
            self._last, self._writer = writer, None
            log.info("stopped in %.2f s; %d messages in %s", time.monotonic() - t0, writer.messages,
                     ", ".join(str(p) for p in writer.files))
            return self.status()

    def status(self) -> RecorderStatus:
        with self._lock:
            writer = self._writer or self._last
            if writer is None:
                return RecorderStatus(recording=False)
            return RecorderStatus(
                recording=self.recording,
                path=str(writer.path),
                files=[str(p) for p in writer.files],
                started_ns=self._started_ns,
                messages=writer.messages,
                garbage=writer.garbage,
                dropped=self.dropped + writer.dropped_keys,
                lost=writer.lost,
                queue=len(self._queue),
                queue_max=self.queue_max,
                bytes=writer.bytes,
                channels=writer.channels,
                errors=self.errors,
                last_error=self.last_error,
                stopped_reason=self.stopped_reason,
                queue_bytes=self._queued_bytes,
                pruned=[str(p) for p in writer.pruned],
            )

    def close(self) -> None:
        """Stop and undeclare the queryables."""
        self.stop()
        for q in self._queryables:
            q.undeclare()
        self._queryables = []

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread

    def _drain(self, writer: LogWriter) -> None:
        queue = self._queue
        pop = queue.popleft
        batch_limit = 512  # bounded batches keep tick() (flush, rotation) on time under load
        failed: OSError | None = None
        try:
            while failed is None:
                n = len(queue)
                if n == 0:
                    if self._draining.is_set():
                        break
                    failed = self._tick(writer)
                    time.sleep(0.002)  # idle poll: a wake-up per sample would cost the callback a lock
                    continue
                if self._draining.is_set() and time.monotonic() > self._drain_until:
                    break  # stop() drops the rest: stopping is bounded in time
                if n > self.queue_max:
                    self.queue_max = n
                size = 0
                for i in range(min(n, batch_limit)):
                    if i & 31 == 31:
                        # Hand the GIL over: a Zenoh thread waiting for it (to deliver the next sample)
                        # would otherwise wait out the 5 ms switch interval, and a socket that is not
                        # read makes DROP publishers drop what they send us.
                        time.sleep(0)
                        if self._draining.is_set() and time.monotonic() > self._drain_until:
                            break
                    try:
                        tag, sample, recv_ns, nbytes = pop()
                    except IndexError:  # stop() gave up waiting and dropped the queue: this thread is done
                        return
                    size += nbytes
                    try:
                        self._handle(writer, tag, sample, recv_ns)
                    except OSError as e:
                        failed = e
                        break
                    except Exception as e:
                        self.errors += 1
                        self.last_error = f"{type(e).__name__}: {e}"
                        self._warn(logging.ERROR, "recording a sample failed: %r", e)
                with self._queue_lock:
                    self._queued_bytes -= size
                if failed is None:
                    failed = self._tick(writer)
        finally:
            if failed is not None:
                self._fail(writer, failed)
            else:
                try:
                    writer.close()
                except Exception as e:
                    self.errors += 1
                    self.last_error = f"finishing {writer.path}: {e}"
                    log.exception("finishing %s failed", writer.path)

    def _fail(self, writer: LogWriter, error: OSError) -> None:
        """A write failed: the file cannot be trusted past its last complete chunk. Stop recording, say why."""
        what = "disk full" if error.errno == errno.ENOSPC else (error.strerror or type(error).__name__)
        self.errors += 1
        self.last_error = f"writing {writer.path}: {type(error).__name__}: {error}"
        self.stopped_reason = (f"{what} writing {writer.path}: recording stopped; the file is readable up to its last "
                               "complete chunk")
        log.error("%s", self.stopped_reason)
        self._undeclare_subscribers()
        self._discard_queue()
        writer.abandon()

    def _tick(self, writer: LogWriter) -> OSError | None:
        try:
            writer.tick()
        except OSError as e:  # a full disk, a vanished directory
            return e
        except Exception as e:
            self.errors += 1
            self.last_error = f"writing {writer.path}: {type(e).__name__}: {e}"
            self._warn(logging.ERROR, "writing %s failed: %r", writer.path, e)
        return None

    def _handle(self, writer: LogWriter, tag: int, sample: zenoh.Sample, recv_ns: int) -> None:
        key = str(sample.key_expr)
        if tag == _SAMPLE:
            self._keys.see(key)  # the next samples on it are routed from Zenoh's cache
        if tag == _LIVELINESS:
            writer.write_liveliness(key, sample.kind == zenoh.SampleKind.PUT, recv_ns)
            return
        if sample.kind != zenoh.SampleKind.PUT:
            self.deletes += 1  # nothing in zee deletes keys; a DELETE has no payload to keep
            return
        route = writer.routes.get(key) or writer.route(key)
        if route is None:
            writer.dropped_keys += 1
            return
        data = sample.payload.to_bytes()
        encoding = sample.encoding
        fmt: bus.WireFormat
        if encoding == _MSGPACK:
            fmt = "msgpack"
        elif encoding == _JSON:
            fmt = "json"
        else:
            fmt = bus.wire_format(encoding, data)
        if route.latched or tag == _LATCHED:
            # Latched keys arrive through both subscriptions: keep one copy per publication.
            ts = sample.timestamp
            # Without timestamping on the publisher, identical bytes are the best identity left.
            stamp = str(ts) if ts is not None else f"payload:{zlib.crc32(data)}"
            seen = self._recent[key]
            if stamp in seen:
                return
            seen.append(stamp)
            writer.write_routed(route, data, fmt, recv_ns, _source_ns(sample))
            return
        writer.write_routed(route, data, fmt, recv_ns, None if route.has_stamp else _source_ns(sample))


# =========================================================================== CLI


def cmd_record(args: argparse.Namespace) -> int:
    """``zee record``: record until SIGINT/SIGTERM (or ``--duration``); prints the final status as JSON."""
    try:
        options = WriterOptions(
            store=args.format,
            compression=args.compression,
            zstd_level=args.zstd_level,
            chunk_size=int(args.chunk_size * 1024),
            flush_interval_s=args.flush_interval,
            split_bytes=int(args.split_size * 1e6) if args.split_size else None,
            split_seconds=args.split_time,
            budget_bytes=int(args.budget * 1e6) if args.budget else None,
        )
        if args.queue < 1:
            raise ValueError("--queue must be at least 1")
    except ValueError as e:
        print(f"zee record: {e}", file=sys.stderr)
        return 2
    space = key_space_from_args(args)
    if args.nice:
        # The control loops come first: on a busy host the scheduler should starve the recorder (which
        # buffers) rather than a HAL or a commander.
        os.nice(args.nice)
    stop = bus.StopEvent()
    with bus.stop_on_signals(stop), open_session_from_args(args) as session:
        recorder = Recorder(session, args.output, space=space, options=options, queue_size=args.queue,
                            queue_bytes=int(args.queue_mb * 2**20), keys=args.key or None)
        try:
            if not args.paused:
                try:
                    status = recorder.start()
                except FileExistsError as e:
                    print(f"zee record: {e}", file=sys.stderr)
                    return 2
                print(f"recording to {status.path} (Ctrl-C stops)", file=sys.stderr, flush=True)
            else:
                print(f"paused; start with a query on {recorder_key(space, 'start')}", file=sys.stderr, flush=True)
            deadline = time.monotonic() + args.duration if args.duration else None
            while not stop.wait(0.1):
                if deadline is not None and time.monotonic() >= deadline:
                    break
            if args.nice:
                _restore_priority()
            final = recorder.stop()
        finally:
            recorder.close()
    sys.stdout.buffer.write(msgspec.json.encode(final) + b"\n")
    sys.stdout.flush()
    return 0


RECORD_EPILOG = """\
The log is MCAP: one channel per key (topic = the Zenoh key), the bus's msgpack payloads with each
type's JSON Schema attached; 'zee log export LOG -o OUT.mcap' writes the JSON copy Foxglove opens
(or record with --format json, Foxglove-readable at once but good for fewer messages per second).
log_time is the receive time, publish_time the message's stamp_ns: their difference is the
latency. Payloads that do not decode are kept as raw bytes on '<key>/@garbage'; liveliness changes
go to 'zee/@liveliness'. Chunks are flushed every --flush-interval seconds, so a crash (even
kill -9) loses at most about that much; 'zee log info' reads such a file up to its last chunk.

Control while running: 'zee/@recorder/start' (payload {"name": "..."} optional),
'zee/@recorder/stop', 'zee/@recorder/status'.
"""


def add_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``record`` to a ``zee`` CLI (see :func:`zee.logtools.add_commands` for ``replay`` and ``log``)."""
    p = subparsers.add_parser(
        "record",
        help="record all zee traffic to MCAP (Foxglove-readable)",
        description="Record every zee/** message and liveliness change to MCAP files until Ctrl-C, "
        "SIGTERM or --duration. Prints the final status as JSON on stdout.",
        epilog=RECORD_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-o", "--output", default="recordings", metavar="PATH",
                   help="directory for the logs (named zee-<UTC time>.mcap), or a .mcap file (default recordings/)")
    p.add_argument("--key", action="append", metavar="KEYEXPR",
                   help="record only these key expressions (repeatable; default <base>/**)")
    p.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds")
    p.add_argument("--paused", action="store_true", help="wait for a zee/@recorder/start query before recording")
    p.add_argument("--split-size", type=non_negative, default=DEFAULT_SPLIT_MB, metavar="MB",
                   help=f"start a new file (<name>_001.mcap, ...) every MB megabytes (default {DEFAULT_SPLIT_MB:g}; "
                   "0: never)")
    p.add_argument("--budget", type=non_negative, default=DEFAULT_BUDGET_MB, metavar="MB",
                   help=f"keep the recorder's logs in the output directory within MB megabytes: at each new file the "
                   f"oldest zee-*.mcap logs (and earlier parts of this recording) are deleted (default "
                   f"{DEFAULT_BUDGET_MB:g}; 0: keep everything)")
    p.add_argument("--split-time", type=positive, metavar="S", help="start a new file every S seconds")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd", help="chunk compression")
    p.add_argument("--zstd-level", type=int, default=3, metavar="N",
                   help="zstd level 1..19: lower is faster, higher is smaller (default 3)")
    p.add_argument("--chunk-size", type=positive, default=256, metavar="KIB",
                   help="uncompressed chunk size (default 256 KiB)")
    p.add_argument("--flush-interval", type=positive, default=0.5, metavar="S",
                   help="close and flush a chunk at least this often: the most a crash loses (default 0.5)")
    p.add_argument("--format", choices=("msgpack", "json"), default="msgpack",
                   help="message encoding in the log: msgpack (the bus bytes, fastest; default; 'zee log export' "
                   "makes a Foxglove-readable JSON copy) or json (Foxglove-readable as recorded, slower)")
    p.add_argument("--nice", type=int, default=10, metavar="N",
                   help="lower this process's CPU priority by N (default 10) so that on a busy host control loops "
                   "win; measured on 2 cores while recording 20 000 msg/s: control-path p99 about 0.4 ms instead "
                   "of 1.1 ms. 0 keeps the priority")
    p.add_argument("--queue", type=int, default=DEFAULT_QUEUE, metavar="N",
                   help=f"samples buffered between Zenoh and the writer before dropping (default {DEFAULT_QUEUE})")
    p.add_argument("--queue-mb", type=positive, default=DEFAULT_QUEUE_BYTES / 2**20, metavar="MIB",
                   help=f"memory of the samples buffered between Zenoh and the writer (payloads + {QUEUE_ITEM_BYTES} B "
                   f"each) before dropping (default {DEFAULT_QUEUE_BYTES / 2**20:g} MiB)")
    add_session_arguments(p, prefix=True)
    p.set_defaults(run=cmd_record)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m zee.recorder record ...`` (the same as ``zee record``)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    parser = argparse.ArgumentParser(prog="zee")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_commands(sub)
    args = parser.parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    return run(args)


def _restore_priority() -> None:
    """Back to normal priority for every thread (Linux nice is per thread), where permitted (CAP_SYS_NICE, e.g. root
    in a container): a stopping recorder must leave within its deadline rather than yield to control loops, and on
    a saturated host a nice-10 process gets about 1 % of a core."""
    with contextlib.suppress(OSError):
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, int(tid), 0)


def _exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: the files are closed and the session too, and at ``--nice 10`` on a
    busy host the teardown alone (freeing every module) took 2-3 s after SIGTERM."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@contextlib.contextmanager
def recording(
    session: zenoh.Session, output: str | Path, **kwargs: Any
) -> Iterator[Recorder]:
    """A started :class:`Recorder` for the duration of a ``with`` block (stopped and closed after)."""
    recorder = Recorder(session, output, **kwargs)
    try:
        recorder.start()
        yield recorder
    finally:
        recorder.close()


if __name__ == "__main__":
    _exit_now(main())
