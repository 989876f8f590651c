"""The faults of the HERI HAL (``Fault.code`` values) and how an XBot2 error maps to one.

*Conditions* (lost, stale, safety, service timeout, ...) are reported in every state while they hold;
*events* (restart, protocol errors, command timeout, ...) for a while after they last happened.
"""

from __future__ import annotations

import enum

from schemas.messages import Fault
from zee.errors import ZeeError

from .xbot2.errors import (
    CountMismatchError,
    NonFiniteValueError,
    OversizedBufferError,
    ServiceFailedError,
    ServiceReplyError,
    ServiceTimeoutError,
    ServiceYamlError,
    ShortBufferError,
    TruncatedMessageError,
)


class HeriFault(enum.StrEnum):
    """Fault codes of this HAL (``Fault.code``)."""

    # conditions
    LOST = "xbot2_lost"  # no valid state for lost_after_s, or no server to connect to
    STALE = "xbot2_stale"  # no new state for more than stale_cycles cycles, or the last one is old
    SAFETY_TRIGGERED = "safety_triggered"  # health: XBot2's joint-safety flag is latched (§7.2)
    UNHEALTHY = "xbot2_unhealthy"  # health: zmq_io not Running, or its state publishing stalled
    SERVICE_TIMEOUT = "xbot2_service_timeout"  # a service call got no reply in time
    SERVICE_FAILED = "xbot2_service_failed"  # a service replied success: false
    BAD_REPLY = "xbot2_bad_reply"  # a service reply that is not the YAML the spec describes
    JOINT_MISSING = "xbot2_joint_missing"  # joint_names lacks an actuated joint of the hand model
    NOT_APPLIED = "xbot2_not_applied"  # the pos_ref feedback shows none of this HAL's recent references
    # events
    RESTARTED = "xbot2_restarted"  # state seq went backwards: a new server instance
    OUT_OF_ORDER = "xbot2_out_of_order"  # seq advanced but the stamp went backwards
    COMMAND_TIMEOUT = "xbot2_command_timeout"  # no command sent for > 1 s: the server released the hand
    STATE_SHORT = "xbot2_state_short"
    STATE_TRUNCATED = "xbot2_state_truncated"
    STATE_OVERSIZED = "xbot2_state_oversized"
    JOINT_COUNT_MISMATCH = "xbot2_joint_count_mismatch"
    STATE_NON_FINITE = "xbot2_state_non_finite"
    PROTOCOL_ERROR = "xbot2_protocol_error"  # any other malformed traffic
    REFERENCE_INVALID = "reference_invalid"  # a non-finite reference reached move(); nothing was sent


def fault_code_of(exc: BaseException) -> HeriFault:
    """The fault code for an error of the codec or client (most specific class first)."""
    for kind, code in (
        (ShortBufferError, HeriFault.STATE_SHORT),
        (TruncatedMessageError, HeriFault.STATE_TRUNCATED),
        (OversizedBufferError, HeriFault.STATE_OVERSIZED),
        (CountMismatchError, HeriFault.JOINT_COUNT_MISMATCH),
        (NonFiniteValueError, HeriFault.STATE_NON_FINITE),
        (ServiceTimeoutError, HeriFault.SERVICE_TIMEOUT),
        (ServiceFailedError, HeriFault.SERVICE_FAILED),
        (ServiceYamlError, HeriFault.BAD_REPLY),
        (ServiceReplyError, HeriFault.BAD_REPLY),
    ):
        if isinstance(exc, kind):
            return code
    return HeriFault.PROTOCOL_ERROR


class XBot2Unavailable(ZeeError, RuntimeError):
    """Raised by ``sense()`` only while the hand has never been read (there is nothing to report)."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(f"{fault.code}: {fault.message}")
        self.code = fault.code
        self.fault = fault
