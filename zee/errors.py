"""Typed errors: the one root, :class:`ZeeError`, of every error zee raises on purpose.

Every error has a stable, machine-readable ``code`` and the :class:`~schemas.messages.ErrorCode` it is sent as
when a service refuses a request with it (``reply_code``; the transport, ``zee.bus``, does that mapping once).
This module imports no transport, so the pure cores (model, extraction, the commander's and the HAL's cores)
raise these without pulling in Zenoh.
"""

from __future__ import annotations

from pathlib import Path

from schemas.messages import ErrorCode


class ZeeError(Exception):
    """Base of every error zee reports to a user. `code` is stable and machine-readable; `message` is the
    human text (also what an error reply carries); `reply_code` is the wire code a service answers with."""

    code: str = "error"
    reply_code: ErrorCode = ErrorCode.INTERNAL

    def __init__(self, message: str = "") -> None:
        super().__init__(message)
        self.message = message


class RpcError(ZeeError):
    """A request refused (or unanswered) with a wire :class:`~schemas.messages.ErrorCode`: what a core raises to
    refuse a request, what ``zee.bus.call`` raises for an error reply. ``code`` is that wire code."""

    code: ErrorCode
    reply_code: ErrorCode

    def __init__(self, code: ErrorCode | str, message: str = "") -> None:
        super().__init__(message)
        self.code = self.reply_code = ErrorCode(code)

    def __str__(self) -> str:
        return f"{self.code.value}: {self.message}" if self.message else self.code.value


class Unreachable(ZeeError):
    """What a command needs is not on the bus (no token, nothing serving the key) within its timeout."""

    code = "unreachable"
    reply_code = ErrorCode.UNAVAILABLE


class HandDescriptionError(ZeeError):
    """A URDF/SRDF/xacro/definition file is unusable. Names the file, line and element where known."""

    code = "bad_description"
    reply_code = ErrorCode.BAD_REQUEST

    def __init__(
        self,
        problem: str,
        file: str | Path | None = None,
        line: int | None = None,
        element: str | None = None,
    ) -> None:
        self.problem = problem
        self.file = str(file) if file is not None else None
        self.line = line
        self.element = element
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.file or ""
        if self.line is not None:
            where += f":{self.line}"
        parts = [p for p in (where, self.element) if p]
        return ": ".join([*parts, self.problem])


class MissingFile(HandDescriptionError):
    code = "missing_file"


class XmlSyntaxError(HandDescriptionError):
    code = "xml_syntax"


class UnknownReference(HandDescriptionError):
    """The SRDF (or a mimic tag, or a definition) names a link or joint the URDF lacks."""

    code = "unknown_reference"


class NoActuatedJoint(HandDescriptionError):
    code = "no_actuated_joint"


class MimicCycle(HandDescriptionError):
    code = "mimic_cycle"


class BadExpression(HandDescriptionError):
    code = "bad_expression"


class MissingMesh(HandDescriptionError):
    code = "missing_mesh"


class DegenerateMesh(HandDescriptionError):
    """A collision mesh with no volume (fewer than four points, or all in one plane or on one line)."""

    code = "degenerate_mesh"


class LimitExceeded(HandDescriptionError):
    """An input is larger than zee's configured limit (see zee/model/limits.py); the message says how to raise it."""

    code = "limit_exceeded"
    reply_code = ErrorCode.LIMIT_EXCEEDED
