"""The ``health`` service's data (spec §6.2, with the V3a extras of §6.3) and the health predicate
the spec recommends."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

from .errors import ServiceReplyError
from .state import STALE_STATE_AGE_S


@dataclass(frozen=True)
class HealthData:
    """``health`` reply data (§6.2 V3b fields; the V3a extras of §6.3 are None when absent)."""

    zmq_io_state_ok: bool
    zmq_io_state: str
    safety_enabled: bool
    filter_enabled: bool
    filter_cutoff_hz: float
    safety_triggered: bool
    state_last_publish_age_s: float
    state_last_seq: int | None = None
    state_publish_count: int | None = None
    cmd_last_seq: int | None = None
    cmd_last_session_id: int | None = None
    cmd_last_recv_age_s: float | None = None
    cmd_timeout_active: bool | None = None

    def is_healthy(self, max_state_age_s: float = STALE_STATE_AGE_S) -> bool:
        """The predicate recommended in §6.2 (a missing reply must be counted as unhealthy too)."""
        return (
            self.zmq_io_state_ok
            and self.zmq_io_state == "Running"
            and not self.safety_triggered
            and 0.0 <= self.state_last_publish_age_s <= max_state_age_s
        )


_HEALTH_REQUIRED: Final[dict[str, type | tuple[type, ...]]] = {
    "zmq_io_state_ok": bool,
    "zmq_io_state": str,
    "safety_enabled": bool,
    "filter_enabled": bool,
    "filter_cutoff_hz": (int, float),
    "safety_triggered": bool,
    "state_last_publish_age_s": (int, float),
}
_HEALTH_OPTIONAL: Final[dict[str, type | tuple[type, ...]]] = {
    "state_last_seq": int,
    "state_publish_count": int,
    "cmd_last_seq": int,
    "cmd_last_session_id": int,
    "cmd_last_recv_age_s": (int, float),
    "cmd_timeout_active": bool,
}


def _typed(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    value = data[key]
    # bool is an int subclass in Python; a YAML 'true' must not pass as a number.
    if isinstance(value, bool) and kind is not bool:
        raise ServiceReplyError(f"health '{key}' is a boolean, expected {kind}")
    if not isinstance(value, kind):
        raise ServiceReplyError(f"health '{key}' is {value!r}, expected {kind}")
    return float(value) if kind == (int, float) and isinstance(value, int | float) else value


def parse_health(data: Any) -> HealthData:
    """Validate a ``health`` (or ``status``) data mapping; unknown extra keys are ignored."""
    if not isinstance(data, Mapping):
        raise ServiceReplyError(f"health data is {type(data).__name__}, not a mapping")
    missing = [k for k in _HEALTH_REQUIRED if k not in data]
    if missing:
        raise ServiceReplyError(f"health data lacks {missing}")
    values: dict[str, Any] = {k: _typed(data, k, kind) for k, kind in _HEALTH_REQUIRED.items()}
    for key, kind in _HEALTH_OPTIONAL.items():
        if key in data and data[key] is not None:
            values[key] = _typed(data, key, kind)
    return HealthData(**values)
