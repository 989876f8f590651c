"""The zee message types a log holds, by name, and the JSON Schema stored with each typed channel."""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import cache
from typing import Any

import msgspec

from schemas.catalog import ActionCatalog
from schemas.export import schema as export_schema
from schemas.hand import HandInfo
from schemas.messages import GoalFeedback, GoalResult, HandState, JointSetpoint
from schemas.recorder import LivelinessChange
from zee.keys import PUBLISHED_TYPES

# Every type published on a key of the space (zee.keys), and the recorder's own liveliness changes.
_LOGGED_TYPES: tuple[type[msgspec.Struct], ...] = (*PUBLISHED_TYPES, LivelinessChange)
MESSAGE_TYPES_BY_NAME: dict[str, type[msgspec.Struct]] = {t.__name__: t for t in _LOGGED_TYPES}
SEQ_TYPES = (HandState, JointSetpoint)
STAMP_TYPES = (HandState, JointSetpoint, GoalFeedback, GoalResult)
LATCHED_TYPES = (HandInfo, ActionCatalog)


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
