"""Payloads on the wire: msgpack by default, JSON for humans, told apart by the declared encoding or by
their first byte."""

from __future__ import annotations

from typing import Any, Literal, TypeVar

import zenoh

from schemas.messages import JSON_ENCODER, MSGPACK_ENCODER, json_decoder, msgpack_decoder

T = TypeVar("T")

MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding.APPLICATION_JSON

WireFormat = Literal["msgpack", "json"]


def _encoding_str(encoding: zenoh.Encoding | str | None) -> str:
    return "" if encoding is None else str(encoding)


def wire_format(encoding: zenoh.Encoding | str | None, data: bytes) -> WireFormat:
    """Decide how a payload is encoded: by its declared encoding, else by sniffing.

    Sniffing is safe because no msgpack map (every zee message) starts with ``{`` (0x7b is a
    positive fixint in msgpack). An empty payload with no declared encoding counts as JSON.
    """
    enc = _encoding_str(encoding).split(";")[0]
    if "json" in enc:
        return "json"
    if "msgpack" in enc:
        return "msgpack"
    # An empty payload comes from a human with a CLI more often than not: answer readably.
    return "json" if not data or data.lstrip()[:1] == b"{" else "msgpack"


def decode_payload(data: bytes, type_: type[T], encoding: zenoh.Encoding | str | None = None) -> T:
    """Decode msgpack or JSON into ``type_`` with validation (raises ``msgspec.MsgspecError``)."""
    if wire_format(encoding, data) == "json":
        result: T = json_decoder(type_).decode(data)
    else:
        result = msgpack_decoder(type_).decode(data)
    return result


def encode_payload(obj: Any, fmt: WireFormat = "msgpack") -> tuple[bytes, zenoh.Encoding]:
    """Encode ``obj`` and return it with the matching Zenoh encoding."""
    if fmt == "json":
        return JSON_ENCODER.encode(obj), JSON
    return MSGPACK_ENCODER.encode(obj), MSGPACK


def payload_bytes(payload: zenoh.ZBytes | None) -> bytes:
    return b"" if payload is None else payload.to_bytes()
