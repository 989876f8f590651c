"""A chunked, indexed MCAP writer whose per-message path is a struct pack and a few appends."""

from __future__ import annotations

import contextlib
import queue
import struct
import sys
import threading
import zlib
from array import array
from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any, BinaryIO, Literal, NamedTuple

import lz4.frame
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

from zee.log.layout import MCAP_MAGIC, PROFILE

Compression = Literal["zstd", "lz4", "none"]


_MSG_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MSG_FIXED = 22  # bytes of a Message record's content before its data
_INDEX_HEADER = struct.Struct("<BQHI")  # opcode, record length, channel, byte length of the (time, offset) pairs


class _ChunkJob(NamedTuple):
    raw: bytes  # the chunk's records, uncompressed
    start: int
    end: int
    messages: int
    message_index: dict[int, array[int]]  # channel -> flat (log time, offset) pairs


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
            for channel_id, entries in job.message_index.items():  # Message Index records, packed in C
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
