"""Reading logs: every message of finished and unfinished MCAP files, in file order."""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import msgspec
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from zee.log.files import LogError, log_files
from zee.log.layout import MCAP_MAGIC, RAW_ENCODING
from zee.log.schema import LATCHED_TYPES, MESSAGE_TYPES_BY_NAME

RECORD_SIZE_LIMIT = 1 << 30  # a damaged length field must not make the reader allocate gigabytes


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


_REPEATED_TYPES = frozenset(t.__name__ for t in LATCHED_TYPES)  # latched: repeated at the start of every rotated part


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
def decoder_for(type_name: str, encoding: str) -> Any:
    msg_type = MESSAGE_TYPES_BY_NAME.get(type_name)
    if encoding == "msgpack":
        return msgspec.msgpack.Decoder(msg_type) if msg_type else msgspec.msgpack.Decoder()
    return msgspec.json.Decoder(msg_type) if msg_type else msgspec.json.Decoder()


def decode(msg: LogMessage) -> Any:
    """The message as its zee type (or plain Python data on an untyped channel); raw bytes for garbage."""
    if msg.garbage or msg.encoding == RAW_ENCODING:
        return msg.data
    return decoder_for(msg.type_name, msg.encoding).decode(msg.data)
