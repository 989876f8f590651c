"""The services the emulated server answers (spec §6.2; the V3a extras of §6.3 with ``flavour="v3a"``;
the client-only ``status`` with ``status_alias``), read from and acting on an :class:`~.core.EmulatorCore`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from ..errors import MissingRequestTypeError, RequestFieldError, ServiceYamlError, UnconvertibleFieldError
from ..services import (
    MSG_MISSING_TYPE,
    MSG_PLUGIN_COMMAND_REFUSED,
    MSG_SAFETY_RESTORE_REFUSED,
    PLUGIN_COMMANDS_V3A,
    ServiceRequest,
    ServiceType,
    decode_request,
    encode_reply,
    unknown_type_message,
)
from .config import MAX_REQUEST_BYTES, PLUGIN_NAME

if TYPE_CHECKING:
    from .core import EmulatorCore

Handler = Callable[[ServiceRequest, float], bytes]


def _always(reply: bytes) -> Handler:
    """A service that answers every request with the same bytes."""
    return lambda _request, _now: reply


def _age_s(stamp_ns: int | None, now: float) -> float:
    return -1.0 if stamp_ns is None else max(0.0, now - stamp_ns * 1e-9)


class EmulatedServices:
    """The service table of one emulated server; :meth:`handle` answers one request."""

    def __init__(self, core: EmulatorCore) -> None:
        self.core = core
        config = core.config
        static = {
            ServiceType.URDF: encode_reply(True, "", config.urdf_text),
            ServiceType.SRDF: encode_reply(True, "", config.srdf_text),
            ServiceType.JOINT_NAMES: encode_reply(True, "", list(core.joint_names)),
            ServiceType.IMU_NAMES: encode_reply(True, "", list(config.imu_names)),
        }
        table: dict[str, Handler] = {str(kind): _always(reply) for kind, reply in static.items()}
        table[ServiceType.SET_FILTER_FREQUENCY_HZ] = self._set_filter
        table[ServiceType.HEALTH] = self._health
        table[ServiceType.PLUGIN_COMMAND] = self._plugin_command
        table[ServiceType.SAFETY_RESTORE] = self._safety_restore
        if config.flavour == "v3a":
            table[ServiceType.PLUGIN_STATUS] = self._plugin_status
            table[ServiceType.SAFETY_STATUS] = self._safety_status
            table[ServiceType.STATE_STATS] = self._state_stats
            table[ServiceType.CMD_STATS] = self._cmd_stats
        if config.status_alias:
            table[ServiceType.STATUS] = self._health
        self._table = table

    def handle(self, raw: bytes, now: float) -> bytes | None:
        """Answer one request. ``None`` means "send no reply" (strict mode, §6.1 hazard)."""
        if len(raw) > MAX_REQUEST_BYTES:
            # Parsing megabytes of YAML would stall the cycle and with it the state stream.
            return self._unanswerable(f"invalid request: {len(raw)} bytes exceed {MAX_REQUEST_BYTES}")
        try:
            request = decode_request(raw)
        except MissingRequestTypeError:
            return encode_reply(False, MSG_MISSING_TYPE)
        except ServiceYamlError as exc:
            return self._unanswerable(f"invalid request: {exc}")
        handler = self._table.get(request.type)
        if handler is None:
            return encode_reply(False, unknown_type_message(request.type))
        try:
            return handler(request, now)
        except UnconvertibleFieldError as exc:
            return self._unanswerable(str(exc))
        except RequestFieldError as exc:
            return encode_reply(False, str(exc))

    def _unanswerable(self, reason: str) -> bytes | None:
        # The real server throws here and never replies (§6.1). DEVIATION by default: reply
        # success: false so the client learns why; --strict-yaml restores the real behaviour.
        self.core.complain(logging.ERROR, "yaml", "bad service request: %s", reason[:200])
        return None if self.core.config.strict_yaml else encode_reply(False, reason)

    def _set_filter(self, req: ServiceRequest, _now: float) -> bytes:
        core = self.core
        enabled = req.bool_field("enabled")  # checked first, as the server does
        cutoff = req.float_field("cutoff_hz")
        # AMBIGUOUS: enable_filter's own acceptance rule is XBot2-internal; the emulator refuses
        # a non-positive or non-finite cutoff when enabling.
        ok = (not enabled) or (math.isfinite(cutoff) and cutoff > 0.0)
        if ok:
            if enabled and not core.filter_enabled:
                core.motors.start_filter()
            core.filter_enabled = enabled
            core.filter_cutoff_hz = cutoff if math.isfinite(cutoff) else core.filter_cutoff_hz
        return encode_reply(ok, "")

    def _health_data(self, now: float) -> dict[str, Any]:
        core = self.core
        data: dict[str, Any] = {
            "zmq_io_state_ok": True,
            "zmq_io_state": "Running",
            "safety_enabled": core.safety_enabled,
            "filter_enabled": core.filter_enabled,
            "filter_cutoff_hz": float(core.filter_cutoff_hz),
            "safety_triggered": core.safety_triggered,
            "state_last_publish_age_s": _age_s(core.last_publish_ns, now),
        }
        if core.config.flavour == "v3a":
            data.update(
                state_last_seq=core.last_state_seq,
                state_publish_count=core.publish_count,
                cmd_last_seq=core.commands.last_seq,
                cmd_last_session_id=core.commands.last_session_id,
                cmd_last_recv_age_s=_age_s(core.commands.last_recv_ns, now),
                cmd_timeout_active=core.timeout_deadline is not None,
            )
        return data

    def _health(self, _req: ServiceRequest, now: float) -> bytes:
        return encode_reply(True, "", self._health_data(now))

    def _plugin_command(self, req: ServiceRequest, _now: float) -> bytes:
        plugin = req.str_field("plugin")
        command = req.str_field("command")
        if self.core.config.flavour == "v3b":
            return encode_reply(False, MSG_PLUGIN_COMMAND_REFUSED)
        if command not in PLUGIN_COMMANDS_V3A:
            return encode_reply(False, f"invalid plugin command '{command}'")
        # The emulator hosts only zmq_io and will not stop itself: only "start" of zmq_io succeeds
        # (a no-op, it is running). AMBIGUOUS/DEVIATION: XBot2 would decide.
        if plugin == PLUGIN_NAME and command == "start":
            return encode_reply(True, "")
        return encode_reply(False, f"failed to send '{command}' to plugin '{plugin}'")

    def _safety_restore(self, _req: ServiceRequest, _now: float) -> bytes:
        if self.core.config.flavour == "v3b":
            return encode_reply(False, MSG_SAFETY_RESTORE_REFUSED)
        # V3a: the restore result is XBot2's; the emulator's flag always restores.
        self.core.clear_safety()
        return encode_reply(True, "")

    def _plugin_status(self, req: ServiceRequest, _now: float) -> bytes:
        plugin = req.str_field("plugin")
        if plugin != PLUGIN_NAME:
            return encode_reply(False, f"failed to read plugin state for '{plugin}'")
        return encode_reply(True, "", {"state": "Running"})

    def _safety_status(self, _req: ServiceRequest, _now: float) -> bytes:
        core = self.core
        return encode_reply(
            True,
            "",
            {
                "safety_enabled": core.safety_enabled,
                "filter_enabled": core.filter_enabled,
                "cutoff_hz": float(core.filter_cutoff_hz),
                "safety_triggered": core.safety_triggered,
            },
        )

    def _state_stats(self, _req: ServiceRequest, now: float) -> bytes:
        core = self.core
        return encode_reply(
            True,
            "",
            {
                "last_seq": core.last_state_seq,
                "publish_count": core.publish_count,
                "last_publish_monotonic_ns": core.last_publish_ns or 0,
                "last_publish_age_s": _age_s(core.last_publish_ns, now),
            },
        )

    def _cmd_stats(self, _req: ServiceRequest, now: float) -> bytes:
        core, commands = self.core, self.core.commands
        remaining = 0.0 if core.timeout_deadline is None else max(0.0, core.timeout_deadline - now)
        return encode_reply(
            True,
            "",
            {
                "last_seq": commands.last_seq,
                "last_session_id": commands.last_session_id,
                "last_recv_monotonic_ns": commands.last_recv_ns or 0,
                "last_recv_age_s": _age_s(commands.last_recv_ns, now),
                "consecutive_steps": core.consecutive_steps,
                "timeout_active": core.timeout_deadline is not None,
                "timeout_remaining_s": remaining,
            },
        )
