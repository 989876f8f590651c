"""The service channel (spec §6): one frame of UTF-8 YAML each way on REQ/REP; requests carry a
``type``, replies ``success``, ``message`` and ``data``.

Both sides are here: a client encodes requests and decodes replies, the emulator decodes requests
(with the field conversions of yaml-cpp that the real server applies) and encodes replies. The
messages the server sends are defined once, as the constants below. ``health`` data has its own
module, :mod:`.health`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final

import yaml

from .errors import (
    InvalidFieldError,
    MissingRequestTypeError,
    RequestFieldError,
    ServiceFailedError,
    ServiceReplyError,
    ServiceYamlError,
    UnconvertibleFieldError,
    UnknownServiceError,
)


class ServiceType(StrEnum):
    """Request ``type`` values. V3b is the target; V3a extras and the client-only ``status`` too."""

    URDF = "urdf"
    SRDF = "srdf"
    JOINT_NAMES = "joint_names"
    IMU_NAMES = "imu_names"
    SET_FILTER_FREQUENCY_HZ = "set_filter_frequency_hz"
    HEALTH = "health"
    PLUGIN_COMMAND = "plugin_command"
    SAFETY_RESTORE = "safety_restore"
    # V3a only (§6.3)
    PLUGIN_STATUS = "plugin_status"
    SAFETY_STATUS = "safety_status"
    STATE_STATS = "state_stats"
    CMD_STATS = "cmd_stats"
    # Called by one pyxbot version, answered by no stored server (§6.4)
    STATUS = "status"


V3B_SERVICES: Final = frozenset(
    {
        ServiceType.URDF,
        ServiceType.SRDF,
        ServiceType.JOINT_NAMES,
        ServiceType.IMU_NAMES,
        ServiceType.SET_FILTER_FREQUENCY_HZ,
        ServiceType.HEALTH,
        ServiceType.PLUGIN_COMMAND,
        ServiceType.SAFETY_RESTORE,
    }
)
V3A_SERVICES: Final = V3B_SERVICES | {
    ServiceType.PLUGIN_STATUS,
    ServiceType.SAFETY_STATUS,
    ServiceType.STATE_STATS,
    ServiceType.CMD_STATS,
}
PLUGIN_COMMANDS_V3A: Final = ("start", "stop", "abort")

MSG_MISSING_TYPE: Final = "missing 'type' field in request"
MSG_PLUGIN_COMMAND_REFUSED: Final = "plugin_command is not permitted from the ZMQ client"
MSG_SAFETY_RESTORE_REFUSED: Final = "safety_restore is not permitted from the ZMQ client"
MSG_SAFETY_RESTORE_FAILED_V3A: Final = "failed to restore XBot joint safety"
_UNKNOWN_PREFIX: Final = "unknown request type: "


def unknown_type_message(request_type: str) -> str:
    return f"{_UNKNOWN_PREFIX}{request_type}"


def _yaml_load(raw: bytes | str, what: str) -> Any:
    try:
        text = raw.decode("utf-8") if isinstance(raw, bytes | bytearray | memoryview) else raw
        return yaml.safe_load(text)
    except UnicodeDecodeError as exc:
        raise ServiceYamlError(f"{what} is not UTF-8: {exc}") from None
    except yaml.YAMLError as exc:
        raise ServiceYamlError(f"{what} is not valid YAML: {exc}") from None
    except RecursionError:  # PyYAML recurses per nesting level: "[[[[…" must not escape
        raise ServiceYamlError(f"{what} is nested too deeply") from None


def _is_scalar(value: Any) -> bool:
    # yaml-cpp's IsScalar: a null node is not a scalar, neither are maps or sequences.
    return value is not None and not isinstance(value, Mapping | list | tuple | set)


def _scalar_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


_BOOL_WORDS: Final = {
    **dict.fromkeys(("true", "yes", "on", "y"), True),
    **dict.fromkeys(("false", "no", "off", "n"), False),
}


@dataclass(frozen=True)
class ServiceRequest:
    """A parsed request: its ``type`` and every other key of the mapping."""

    type: str
    fields: Mapping[str, Any] = field(default_factory=dict)

    def str_field(self, name: str) -> str:
        """Mandatory scalar read as a string (yaml-cpp ``as<std::string>`` accepts any scalar)."""
        value = self.fields.get(name)
        if not _is_scalar(value):
            raise RequestFieldError(name)
        return _scalar_text(value)

    def bool_field(self, name: str) -> bool:
        """Mandatory boolean scalar; scalars that are not booleans cannot be converted."""
        value = self.fields.get(name)
        if not _is_scalar(value):
            raise RequestFieldError(name)
        if isinstance(value, bool):
            return value
        # yaml-cpp also converts quoted boolean words; PyYAML leaves those as strings.
        if isinstance(value, str) and value.strip().lower() in _BOOL_WORDS:
            return _BOOL_WORDS[value.strip().lower()]
        raise UnconvertibleFieldError(name)

    def float_field(self, name: str) -> float:
        """Mandatory number scalar (a numeric string converts too, like yaml-cpp ``as<double>``)."""
        value = self.fields.get(name)
        if not _is_scalar(value):
            raise RequestFieldError(name)
        if isinstance(value, bool):
            raise UnconvertibleFieldError(name)
        if isinstance(value, int | float):
            return float(value)
        try:
            return float(str(value))
        except ValueError:
            raise UnconvertibleFieldError(name) from None


def encode_request(request_type: str, **fields: Any) -> bytes:
    """YAML request as pyxbot writes it: block style, keys sorted (§6.1)."""
    if not isinstance(request_type, str) or not request_type:
        raise InvalidFieldError("request type must be a non-empty string")
    if "type" in fields:
        raise InvalidFieldError("'type' is given by request_type, not as a field")
    doc = {"type": str(request_type), **fields}
    try:
        return yaml.safe_dump(doc, sort_keys=True, default_flow_style=False).encode("utf-8")
    except yaml.YAMLError as exc:
        raise InvalidFieldError(f"request fields not representable in YAML: {exc}") from None


def decode_request(raw: bytes | str) -> ServiceRequest:
    """Server side of §6.1. An empty/null document is a request without ``type``; a document that
    is not YAML or is a scalar/sequence raises :class:`ServiceYamlError` (the case the real server
    never answers)."""
    doc = _yaml_load(raw, "request")
    if doc is None:
        raise MissingRequestTypeError(MSG_MISSING_TYPE)
    if not isinstance(doc, Mapping):
        raise ServiceYamlError(f"request document is a {type(doc).__name__}, not a mapping")
    request_type = doc.get("type")
    if not _is_scalar(request_type):
        raise MissingRequestTypeError(MSG_MISSING_TYPE)
    fields = {str(k): v for k, v in doc.items() if k != "type"}
    return ServiceRequest(type=_scalar_text(request_type), fields=fields)


class _NoData:
    """Marker for replies without a ``data`` key (distinct from ``data: null``)."""

    def __repr__(self) -> str:
        return "NO_DATA"


NO_DATA: Final = _NoData()


@dataclass(frozen=True)
class ServiceReply:
    success: bool
    message: str = ""
    data: Any = None
    has_data: bool = False


def encode_reply(success: bool, message: str = "", data: Any = NO_DATA) -> bytes:
    """YAML reply with keys in the server's order ``success``, ``message``, ``data`` (§6.1)."""
    doc: dict[str, Any] = {"success": bool(success), "message": str(message)}
    if data is not NO_DATA:
        doc["data"] = data
    try:
        return yaml.safe_dump(doc, sort_keys=False, default_flow_style=False, allow_unicode=True).encode()
    except yaml.YAMLError as exc:
        raise InvalidFieldError(f"reply data not representable in YAML: {exc}") from None


def decode_reply(raw: bytes | str) -> ServiceReply:
    """Parse a reply mapping. ``success`` must be a boolean; a missing ``message`` is tolerated."""
    doc = _yaml_load(raw, "reply")
    if not isinstance(doc, Mapping):
        raise ServiceReplyError(f"reply is a {type(doc).__name__}, not a mapping")
    success = doc.get("success")
    if not isinstance(success, bool):
        raise ServiceReplyError(f"reply 'success' is {success!r}, not a boolean")
    message = doc.get("message", "")
    message = "" if message is None else _scalar_text(message)
    return ServiceReply(success=success, message=message, data=doc.get("data"), has_data="data" in doc)


def reply_data(reply: ServiceReply, request_type: str) -> Any:
    """The ``data`` of a successful reply (None when absent); ``success: false`` raises."""
    if not reply.success:
        if reply.message.startswith(_UNKNOWN_PREFIX):
            raise UnknownServiceError(request_type, reply.message)
        raise ServiceFailedError(request_type, reply.message)
    return reply.data if reply.has_data else None


def parse_name_list(data: Any, what: str = "names") -> tuple[str, ...]:
    """``joint_names``/``imu_names`` data: a list of unique strings (``[]`` allowed)."""
    if data is None:
        data = []
    if not isinstance(data, list) or not all(isinstance(n, str) and n for n in data):
        raise ServiceReplyError(f"{what}: expected a list of non-empty strings, got {data!r:.200}")
    if len(set(data)) != len(data):
        raise ServiceReplyError(f"{what}: duplicate names in {data!r:.200}")
    return tuple(data)


def parse_text(data: Any, what: str = "text") -> str:
    """``urdf``/``srdf`` data: a string."""
    if not isinstance(data, str):
        raise ServiceReplyError(f"{what}: expected a string, got {type(data).__name__}")
    return data
