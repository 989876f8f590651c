"""``zee log export``: one finished JSON log for Foxglove (also merges rotated parts, recovers unfinished files)."""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from zee.log.files import LogError, log_files
from zee.log.layout import GARBAGE_SUFFIX, RAW_ENCODING
from zee.log.mcap import McapWriter
from zee.log.reader import FileReport, LogMessage, decode, decoder_for, iter_log
from zee.log.schema import MESSAGE_TYPES_BY_NAME, json_schema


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
                    decoder_for(m.type_name, "json").decode(data)  # NaN became null: not of its type any more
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
