"""The recorder's own messages: its control queryables (``<root>/@recorder/start|stop|status``) and
the liveliness changes it logs on ``<root>/@liveliness``."""

from __future__ import annotations

import msgspec

from schemas.messages import KeyChunk


class LivelinessChange(msgspec.Struct, forbid_unknown_fields=True):
    """A liveliness token appeared (``alive``) or vanished, recorded on ``zee/@liveliness``."""

    key: str
    alive: bool
    hand: str | None = None
    service: str | None = None


class RecordRequest(msgspec.Struct, forbid_unknown_fields=True):
    """Request of ``zee/@recorder/start``: ``name`` is a file stem inside the recorder's directory."""

    name: KeyChunk | None = None


class Empty(msgspec.Struct, forbid_unknown_fields=True):
    """Request of ``zee/@recorder/stop`` and ``status``."""


class RecorderStatus(msgspec.Struct, forbid_unknown_fields=True):
    """Reply of every ``zee/@recorder/*`` queryable, and the last line ``zee record`` prints.

    ``dropped``: samples the recorder did not keep: the queue was full (``queue_size`` samples or
    ``queue_bytes`` bytes), a key beyond the key limit, still queued when a stop's drain time
    ran out, or arrived after a write failed; ``lost``: gaps in the ``seq`` of state and set-point
    streams as received (anything lost anywhere before the recorder). ``stopped_reason``: why the
    recording ended by itself (a full disk, a failed write); None otherwise. ``queue_bytes``: bytes
    (payloads + bookkeeping) waiting for the writer. ``pruned``: old logs deleted to stay within the budget.
    """

    recording: bool
    path: str | None = None
    files: list[str] = []
    started_ns: int | None = None
    messages: int = 0
    garbage: int = 0
    dropped: int = 0
    lost: int = 0
    queue: int = 0
    queue_max: int = 0
    bytes: int = 0
    channels: int = 0
    errors: int = 0
    last_error: str | None = None
    stopped_reason: str | None = None
    queue_bytes: int = 0
    pruned: list[str] = []


RECORDER_TYPES: list[type[msgspec.Struct]] = [LivelinessChange, RecordRequest, Empty, RecorderStatus]
