"""Pinocchio's URDF loading errors, mapped to the file, line and element they are about.

Pinocchio only says "The XML stream does not contain a valid URDF model"; urdfdom, underneath it, prints the
reason on the process's standard error (C++ side). zee captures that output during the load, takes the first
error line as the problem, and finds the joint or link it names in the document to give its line.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from zee.errors import HandDescriptionError
from zee.model.xmlfile import XmlDocument

_LOCK = threading.Lock()
_NAMED = re.compile(r"\b(joint|link)\s*\[([^\]]*)\]", re.IGNORECASE)


class InvalidUrdf(HandDescriptionError):
    code = "invalid_urdf"


class Captured:
    text = ""
    pass_on = True  # write the captured bytes to the real standard error afterwards


@contextmanager
def captured_stderr() -> Iterator[Captured]:
    """Redirect file descriptor 2 (where C++ code writes) for the block. What was written is in `.text`, and
    is passed on to the real standard error unless the block cleared `.pass_on` (it explained it)."""
    captured = Captured()
    with _LOCK, tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            raw = sink.read()
            captured.text = raw.decode(errors="replace")
            if raw and captured.pass_on:
                os.write(2, raw)


def explain(exc: Exception, doc: XmlDocument, stderr_text: str) -> InvalidUrdf:
    """A typed error for Pinocchio's `exc`, naming the element urdfdom complained about where it can."""
    reasons = [line.partition("Error:")[2].strip() for line in stderr_text.splitlines() if "Error:" in line]
    problem = reasons[0] if reasons else str(exc)
    for kind, name in _NAMED.findall(problem):
        for element in doc.root.findall(kind.lower()):
            if element.get("name") == name:
                return InvalidUrdf(f"Pinocchio cannot load it: {problem}", doc.path, doc.line(element),
                                   f"{kind.lower()} '{name}'")
    return InvalidUrdf(f"Pinocchio cannot load it: {problem}", doc.path)


def check_single_parents(doc: XmlDocument) -> None:
    """InvalidUrdf for a link that is the child of two joints. urdfdom keeps the last one, Pinocchio builds the
    subtree below it twice (every joint name in it appearing twice), and nothing later can tell which is meant."""
    parent_of: dict[str, str] = {}
    for joint in doc.root.findall("joint"):
        child = joint.find("child")
        link = child.get("link", "") if child is not None else ""
        name = joint.get("name", "")
        if link in parent_of:
            raise InvalidUrdf(f"link '{link}' is the child of two joints, '{parent_of[link]}' and '{name}': a link has "
                              "one parent joint (remove or rename one)", doc.path, doc.line(joint), f"joint '{name}'")
        parent_of[link] = name
