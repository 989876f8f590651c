"""Size limits on what zee reads, checked before anything expensive is done with it.

A hostile or broken description must fail in milliseconds, not after minutes and gigabytes: Pinocchio's
`Data` grows roughly with the cube of the joint count (500 joints took 7.9 GB), a 100 MB mesh takes a minute
to build a BVH. Each limit has a default that every real hand of both test corpora passes with a wide margin
(the largest, the qb SoftHand, has 70 joints and 38 links; the largest collision mesh is 2 MB), and an
environment variable that raises it: `ZEE_MAX_<NAME>` (e.g. `ZEE_MAX_MOVING_JOINTS=256`).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from zee.errors import LimitExceeded

if TYPE_CHECKING:
    from zee.model.xmlfile import XmlDocument


@dataclass(frozen=True)
class Limit:
    name: str  # what is counted, e.g. "moving joints"
    default: int
    unit: str = ""

    @property
    def variable(self) -> str:
        return "ZEE_MAX_" + self.name.upper().replace(" ", "_")

    @property
    def value(self) -> int:
        text = os.environ.get(self.variable)
        if text is None:
            return self.default
        try:
            value = int(text)
        except ValueError:
            raise LimitExceeded(f"{self.variable}={text!r} is not a whole number") from None
        if value <= 0:
            raise LimitExceeded(f"{self.variable}={text!r} must be positive")
        return value

    def check(self, amount: int, file: str | Path | None = None, line: int | None = None,
              element: str | None = None) -> None:
        """Raise LimitExceeded when `amount` is above the limit, saying how to raise it."""
        limit = self.value
        if amount > limit:
            unit = f" {self.unit}" if self.unit else ""
            raise LimitExceeded(
                f"{amount}{unit} {self.name} is above the limit of {limit}{unit} (raise it with {self.variable}=N)",
                file, line, element,
            )


FILE_BYTES = Limit("file bytes", 16 << 20)  # a URDF, SRDF (after xacro), catalog or definition file; real: < 1 MB
JOINTS = Limit("joints", 512)  # every <joint>, fixed ones included
MOVING_JOINTS = Limit("moving joints", 128)  # Pinocchio's Data at 128: ~150 MB
LINKS = Limit("links", 512)
MESH_BYTES = Limit("mesh bytes", 32 << 20)  # one mesh file
MESH_TOTAL_BYTES = Limit("mesh total bytes", 256 << 20)  # all mesh files of one description
MESH_TRIANGLES = Limit("mesh triangles", 1_000_000)  # one binary STL (read from its header)
EXPRESSION_CHARS = Limit("expression chars", 2000)  # one nlFunPos coupling
EXPRESSION_DEPTH = Limit("expression depth", 64)  # nesting of its syntax tree
DEFINITIONS = Limit("definitions", 10_000)  # custom actions of one hand


def check_counts(doc: XmlDocument) -> None:
    """Refuse a URDF with more joints or links than the limits, from its XML alone."""
    root = doc.root
    LINKS.check(len(root.findall("link")), doc.path)
    joints = root.findall("joint")
    JOINTS.check(len(joints), doc.path)
    MOVING_JOINTS.check(sum(j.get("type") != "fixed" for j in joints), doc.path)


def check_file_size(path: Path, limit: Limit = FILE_BYTES) -> None:
    """Refuse a file over `limit` from its size on disk, before reading it."""
    try:
        size = path.stat().st_size
    except OSError:
        return  # the reader reports a missing or unreadable file itself
    limit.check(size, path)


def check_mesh(path: Path, file: str | Path | None = None, line: int | None = None,
               element: str | None = None) -> int:
    """Refuse a mesh file over the byte limit, or a binary STL over the triangle limit; return its size."""
    size = path.stat().st_size
    MESH_BYTES.check(size, file, line, element)
    if path.suffix.lower() == ".stl" and size >= 84:
        with path.open("rb") as f:
            head = f.read(84)
        if not head.startswith(b"solid"):  # binary STL: 80-byte header, then the triangle count
            (triangles,) = struct.unpack_from("<I", head, 80)
            MESH_TRIANGLES.check(triangles, file, line, element)
    return size
