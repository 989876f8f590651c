"""Received samples into MCAP files: routing by key, validation, garbage, rotation. No Zenoh, no threads."""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import msgspec

from schemas.recorder import LivelinessChange
from zee import bus
from zee.keys import message_type
from zee.log.files import prune_logs
from zee.log.layout import FORMAT_VERSION, GARBAGE_SUFFIX, RAW_ENCODING, StoreFormat
from zee.log.mcap import Compression, McapWriter
from zee.log.schema import LATCHED_TYPES, SEQ_TYPES, STAMP_TYPES, json_schema

log = logging.getLogger("zee.recorder")

Payload = bytes  # not spelled `bytes` inside LogWriter, whose `bytes` property would shadow it for type checkers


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
        self.has_seq = msg_type in SEQ_TYPES
        self.has_stamp = msg_type in STAMP_TYPES
        self.latched = msg_type in LATCHED_TYPES
        self.msgpack_decoder: Any = msgspec.msgpack.Decoder(msg_type) if msg_type else msgspec.msgpack.Decoder()
        self.json_decoder: Any = msgspec.json.Decoder(msg_type) if msg_type else msgspec.json.Decoder()


Outcome = Literal["ok", "garbage", "untyped", "dropped"]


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
        self, key: str, data: Payload, fmt: bus.WireFormat, recv_ns: int, source_ns: int | None = None
    ) -> Outcome:
        """Record one sample received at ``recv_ns`` (wall clock). Never raises on bad payloads."""
        route = self._routes.get(key) or self.route(key)
        if route is None:
            self.dropped_keys += 1
            return "dropped"
        return self.write_routed(route, data, fmt, recv_ns, source_ns)

    def write_routed(
        self, route: _Route, data: Payload, fmt: bus.WireFormat, recv_ns: int, source_ns: int | None = None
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
