"""``python -m zee.recorder record ...``: the recorder's process (``zee up`` and the docs start it by this path).

The recorder lives in :mod:`zee.log`; the names this module held before are re-exported for their importers.
"""

from __future__ import annotations

from schemas.recorder import Empty, LivelinessChange, RecorderStatus, RecordRequest
from zee.cliargs import add_session_arguments, key_space_from_args, session_config_from_args
from zee.keys import LIVELINESS_CHUNK, KeySpace, message_type
from zee.log.files import default_file_name
from zee.log.layout import GARBAGE_SUFFIX, LIVELINESS_TOPIC, MCAP_MAGIC, RAW_ENCODING
from zee.log.mcap import McapWriter
from zee.log.record import add_commands, cmd_record, exit_now, main
from zee.log.recorder import DEFAULT_QUEUE, DEFAULT_QUEUE_BYTES, QUEUE_ITEM_BYTES, Recorder, recording
from zee.log.schema import MESSAGE_TYPES_BY_NAME, inline_refs, json_schema
from zee.log.writer import LogWriter, WriterOptions

__all__ = [
    "DEFAULT_QUEUE",
    "DEFAULT_QUEUE_BYTES",
    "GARBAGE_SUFFIX",
    "LIVELINESS_CHUNK",
    "LIVELINESS_TOPIC",
    "MCAP_MAGIC",
    "MESSAGE_TYPES_BY_NAME",
    "QUEUE_ITEM_BYTES",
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


def recorder_key(space: KeySpace, what: str) -> str:
    """``zee/@recorder/<what>`` under ``space`` (:meth:`zee.keys.KeySpace.recorder`)."""
    return space.recorder(what)


if __name__ == "__main__":
    exit_now(main())
