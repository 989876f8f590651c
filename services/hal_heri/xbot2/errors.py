"""Every error raised for malformed or failed XBot2 ZeroMQ traffic: one hierarchy under
:class:`XBot2ProtocolError` (a :class:`~zee.errors.ZeeError`), so a caller can catch one type and never
crash on bad bytes. Sections of ``shared/docs/xbot2-zmq-protocol.md`` are cited as §n.
"""

from __future__ import annotations

from zee.errors import ZeeError


def invalid_field_message(field_name: str) -> str:
    """What the server replies to a request whose field ``field_name`` is missing or not a scalar (§6.1)."""
    return f"missing or invalid '{field_name}' field"


class XBot2ProtocolError(ZeeError):
    """Base of every error raised for malformed or failed XBot2 ZeroMQ traffic."""

    code = "xbot2_protocol"


class LengthMismatchError(XBot2ProtocolError, ValueError):
    """A binary message whose byte length does not match what its header says."""

    def __init__(self, message: str, *, actual: int, expected: int) -> None:
        super().__init__(message)
        self.actual = actual
        self.expected = expected


class ShortBufferError(LengthMismatchError):
    """Shorter than the fixed header, so not even the counts can be read."""


class TruncatedMessageError(LengthMismatchError):
    """Header readable, but the body is shorter than the counts in the header require."""


class OversizedBufferError(LengthMismatchError):
    """Longer than the counts in the header allow (trailing bytes)."""


class CountMismatchError(XBot2ProtocolError, ValueError):
    """A count is negative, or differs from the N/M fixed by ``joint_names``/``imu_names``."""


class InvalidJointIdError(XBot2ProtocolError, ValueError):
    """A command joint id outside ``[0, N)`` (§5.5 step 5: the whole message is rejected)."""


class NonFiniteValueError(XBot2ProtocolError, ValueError):
    """NaN or ±inf where a finite number is required."""


class InvalidFieldError(XBot2ProtocolError, ValueError):
    """A value handed to an encoder has the wrong shape, type or range."""


class ServiceError(XBot2ProtocolError):
    """Base of the service-channel (REQ/REP YAML) errors."""


class ServiceYamlError(ServiceError, ValueError):
    """Not UTF-8, not YAML, or a YAML document that is not a mapping."""


class MissingRequestTypeError(ServiceError, ValueError):
    """Request mapping without a scalar ``type`` (server replies ``missing 'type' field in request``)."""


class RequestFieldError(ServiceError, ValueError):
    """A service-specific request field is missing or not a scalar (§6.1 field validation)."""

    def __init__(self, field_name: str) -> None:
        super().__init__(invalid_field_message(field_name))
        self.field_name = field_name


class UnconvertibleFieldError(RequestFieldError):
    """A scalar field whose text cannot be converted (the real server throws and never replies, §6.1)."""


class ServiceReplyError(ServiceError, ValueError):
    """A reply (or its ``data``) that does not have the structure the spec describes."""


class ServiceFailedError(ServiceError):
    """The server replied ``success: false``; ``message`` carries its reason verbatim."""

    def __init__(self, request_type: str, message: str) -> None:
        super().__init__(f"service '{request_type}' failed: {message}")
        self.request_type = request_type
        self.message = message


class UnknownServiceError(ServiceFailedError):
    """``success: false`` with ``unknown request type: <type>`` (e.g. a V3a-only service on V3b)."""


class XBot2TimeoutError(XBot2ProtocolError, TimeoutError):
    """Nothing arrived in time (raised by the socket client, defined here to keep one hierarchy)."""


class ServiceTimeoutError(XBot2TimeoutError):
    """No reply to a service request within the timeout (also what a malformed request gets, §6.1)."""


class StateTimeoutError(XBot2TimeoutError):
    """No state message within the timeout."""
