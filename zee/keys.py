"""Names in the key space (DESIGN §7): a hand id, an action or service name is exactly one Zenoh key chunk.

Zenoh-free, so the pure cores validate names without importing the transport (``zee.bus`` re-exports these).
"""

from __future__ import annotations

from schemas.messages import KEY_CHUNK_RE, ErrorCode
from zee.errors import ZeeError

__all__ = ["MAX_CHUNK", "InvalidHandId", "InvalidKeyChunk", "validate_chunk", "validate_hand_id"]

MAX_CHUNK = 128  # characters: a name, never a payload


class InvalidKeyChunk(ZeeError, ValueError):
    """A name that must be exactly one Zenoh key chunk is not."""

    code = "invalid_name"
    reply_code = ErrorCode.BAD_REQUEST


class InvalidHandId(InvalidKeyChunk):
    code = "invalid_hand_id"


def validate_chunk(value: str, what: str = "name") -> str:
    """Return ``value`` if it is one key chunk (non-empty, no ``/ * $ # ?`` or whitespace)."""
    if not isinstance(value, str) or not KEY_CHUNK_RE.match(value) or len(value) > MAX_CHUNK:
        raise InvalidKeyChunk(f"invalid {what} {value!r}: need one key chunk without / * $ # ? or spaces")
    return value


def validate_hand_id(hand: str) -> str:
    """Return ``hand`` if it is a valid hand id, else raise :class:`InvalidHandId`."""
    try:
        return validate_chunk(hand, "hand id")
    except InvalidKeyChunk as e:
        raise InvalidHandId(e.message) from None
