"""Export the JSON Schema of every top-level message to `schemas/json/`, so other languages can generate types.

Run `python -m schemas.export` after changing a Struct; a test fails while the files and the code disagree.
"""

from __future__ import annotations

import sys
from pathlib import Path

import msgspec

from schemas.catalog import ActionCatalog, ActionListing, ListRequest
from schemas.custom import (
    Defined,
    DefinitionFile,
    DefinitionRequest,
    Described,
    DescribeRequest,
    Undefined,
    UndefineRequest,
)
from schemas.hand import HandInfo
from schemas.messages import MESSAGE_TYPES
from schemas.recorder import RECORDER_TYPES
from schemas.sim import SIM_TYPES

JSON_DIR = Path(__file__).parent / "json"
TOP_LEVEL: list[type] = [HandInfo, ActionCatalog, ListRequest, ActionListing, DefinitionFile, DefinitionRequest,
                         Defined, UndefineRequest, Undefined, DescribeRequest, Described, *MESSAGE_TYPES, *SIM_TYPES,
                         *RECORDER_TYPES]


# Rules msgspec cannot state from the field types alone, added to the type's definition in the schema.
EXTRA: dict[str, dict[str, object]] = {
    "GraspGoal": {
        # Not both (a null counts as absent); neither is valid for timed actions, the commander refuses it
        # for the others.
        "not": {"required": ["closure", "aperture"],
                "properties": {"closure": {"type": "number"}, "aperture": {"type": "number"}}},
    },
}


def schema(t: type) -> dict[str, object]:
    """The JSON Schema of ``t`` with :data:`EXTRA` applied to every definition it contains."""
    out: dict[str, object] = msgspec.json.schema(t)
    defs = out.get("$defs", {})
    assert isinstance(defs, dict)
    for name, extra in EXTRA.items():
        if name in defs:
            defs[name].update(extra)
    return out


def exported() -> dict[str, bytes]:
    """File name → content of every schema file, as the code defines them now."""
    return {
        f"{t.__name__}.schema.json": msgspec.json.format(msgspec.json.encode(schema(t)), indent=2) + b"\n"
        for t in TOP_LEVEL
    }


def main() -> int:
    files = exported()
    JSON_DIR.mkdir(exist_ok=True)
    for stale in set(p.name for p in JSON_DIR.glob("*.schema.json")) - set(files):
        (JSON_DIR / stale).unlink()
    for name, content in files.items():
        (JSON_DIR / name).write_bytes(content)
    print(f"wrote {len(files)} schemas to {JSON_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
