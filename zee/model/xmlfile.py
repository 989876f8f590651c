"""XML loading that remembers line numbers, so every error can point at the offending element."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers import expat

from zee.errors import MissingFile, XmlSyntaxError
from zee.model.limits import check_file_size


@dataclass
class XmlDocument:
    path: Path
    root: ET.Element
    lines: dict[int, int] = field(default_factory=dict)

    def line(self, element: ET.Element) -> int | None:
        return self.lines.get(id(element))


def read_text(path: Path) -> str:
    if not path.is_file():
        raise MissingFile("file not found", file=path)
    check_file_size(path)
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissingFile(f"cannot read: {exc}", file=path) from None


def parse_xml(text: str, path: Path, root_tag: str) -> XmlDocument:
    """Parse `text` (read from `path`) keeping the line of every element; the root must be `root_tag`."""
    builder = ET.TreeBuilder()
    parser = expat.ParserCreate()
    lines: dict[int, int] = {}

    def start(tag: str, attrs: dict[str, str]) -> None:
        lines[id(builder.start(tag, attrs))] = parser.CurrentLineNumber

    parser.StartElementHandler = start
    parser.EndElementHandler = builder.end
    parser.CharacterDataHandler = builder.data
    try:
        parser.Parse(text, True)
    except expat.ExpatError as exc:
        raise XmlSyntaxError(f"XML syntax error: {expat.errors.messages[exc.code]}", path, exc.lineno) from None
    root = builder.close()
    if root.tag != root_tag:
        raise XmlSyntaxError(f"root element is <{root.tag}>, expected <{root_tag}>", path, 1)
    return XmlDocument(path, root, lines)
