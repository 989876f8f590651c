"""Wire messages of the online system (HAL, commander, clients).

Every message is a ``msgspec.Struct`` that rejects unknown fields and carries its constraints as
``Meta`` annotations or ``__post_init__`` checks, so a payload is validated while it is decoded
(constructors do not validate; build untrusted values with ``msgspec.convert`` or decode them).

Conventions:

* ``stamp_ns`` is wall-clock time (``time.time_ns()``), comparable across machines and usable as
  an MCAP log time.
* ``seq`` counts messages per publisher from 0; a gap means lost samples.
* Every float that is a position, velocity, effort, closure or time is finite: NaN and ±inf are refused
  at decode (``Finite`` and the bounded number types below), so they never reach a control loop.
* Joint vectors are parallel lists keyed by ``names``; per-goal summaries use ``{joint: value}``
  maps because they are read by people and other languages more often than by control loops.
"""

from __future__ import annotations

import enum
import math
import re
import sys
from collections.abc import Callable
from functools import cache
from typing import Annotated, Any, TypeVar

import msgspec
from msgspec import Meta

# One key-expression chunk: no separators, wildcards, DSL or selector characters, no whitespace.
KEY_CHUNK_PATTERN = r"^[^/*$#?\s]+$"
KEY_CHUNK_RE = re.compile(KEY_CHUNK_PATTERN)

KeyChunk = Annotated[str, Meta(min_length=1, max_length=128, pattern=KEY_CHUNK_PATTERN)]
"""A hand id, goal id or service name: exactly one Zenoh key chunk."""
JointName = Annotated[str, Meta(min_length=1)]
Count = Annotated[int, Meta(ge=0)]
StampNs = Annotated[int, Meta(ge=0)]
FLOAT_MAX = sys.float_info.max
# Bounds reject NaN and ±inf at decode (a NaN fails every comparison), in C: no per-message Python cost.
Finite = Annotated[float, Meta(ge=-FLOAT_MAX, le=FLOAT_MAX, description="a finite number")]
Percent = Annotated[float, Meta(ge=0.0, le=100.0)]
Positive = Annotated[float, Meta(gt=0.0, le=FLOAT_MAX)]
NonNegative = Annotated[float, Meta(ge=0.0, le=FLOAT_MAX)]
MIN_MAX_VELOCITY = 1e-3  # rad/s or m/s: a slower cap would turn a grasp into hours of motion
FaultCodeStr = Annotated[str, Meta(min_length=1, max_length=64, pattern=r"^[a-z][a-z0-9_]*$")]


class Message(msgspec.Struct, forbid_unknown_fields=True):
    """Base of every wire message (config is inherited by subclasses)."""


def _check_parallel(names: list[str], **vectors: list[float] | None) -> None:
    """Raise ValueError unless names are unique and every given vector matches their length."""
    if len(set(names)) != len(names):
        raise ValueError("joint names must be unique")
    for field, values in vectors.items():
        if values is not None and len(values) != len(names):
            raise ValueError(f"`{field}` has {len(values)} values for {len(names)} joint names")


def _check_finite(**vectors: list[float] | None) -> None:
    # NaN/inf must never reach an actuator; Meta bounds cannot express this for list items.
    for field, values in vectors.items():
        if values is not None and not all(map(math.isfinite, values)):
            raise ValueError(f"`{field}` contains a non-finite value")


# --------------------------------------------------------------------------- errors (queryables)


class ErrorCode(enum.StrEnum):
    """Why a request failed. Server-side codes come back in an :class:`ErrorReply`; the last three
    are produced by the client helper when no usable reply arrived."""

    BAD_REQUEST = "bad_request"  # payload undecodable, wrong types, constraint violated
    UNKNOWN_HAND = "unknown_hand"
    UNKNOWN_ACTION = "unknown_action"
    UNKNOWN_ELEMENT = "unknown_element"  # finger / pair / actuator not valid for the action
    UNKNOWN_GOAL = "unknown_goal"
    OUT_OF_RANGE = "out_of_range"  # e.g. an aperture the pinch cannot reach
    NO_HAL = "no_hal"  # the hand's HAL is not alive
    HAL_FAULT = "hal_fault"  # the HAL reports a fatal fault (not activated, link lost, ...): nothing is sent
    EXISTS = "exists"  # a definition with that name already exists
    LIMIT_EXCEEDED = "limit_exceeded"  # larger than a configured limit (the message names it)
    INTERNAL = "internal"  # the service failed; see its log
    TIMEOUT = "timeout"  # client side: the queryable did not answer in time
    UNAVAILABLE = "unavailable"  # client side: no queryable serves the key
    BAD_REPLY = "bad_reply"  # client side: the reply did not decode as the expected type


class ErrorReply(Message):
    """Payload of every ``query.reply_err`` in zee."""

    code: ErrorCode
    message: str = ""


# --------------------------------------------------------------------------- HAL stream messages


class FaultCode(enum.StrEnum):
    """Fault codes the HAL base itself reports. HAL authors may use their own snake_case codes."""

    SENSE_FAILED = "sense_failed"  # sense() raised or returned malformed data
    MOVE_FAILED = "move_failed"  # move() raised
    WATCHDOG = "watchdog"  # set-points stopped; holding the last reference
    SETPOINT_REJECTED = "setpoint_rejected"  # a set-point named unknown joints or another hand


class Fault(Message, frozen=True):  # type: ignore[misc]  # msgspec allows it; mypy's dataclass rule does not
    code: FaultCodeStr
    joint: str | None = None
    message: str = ""
    # The hand is not under control while this fault holds (stream lost, safety stop, sense failing):
    # a commander aborts the running goal instead of judging its motion.
    fatal: bool = False


class BlockedBy(enum.StrEnum):
    """What blocks a stalled joint, as far as the HAL knows."""

    OBJECT = "object"
    FINGER = "finger"  # another finger (or the palm) of the same hand
    UNKNOWN = "unknown"


class HandState(Message):
    """Published by the HAL every cycle on ``<hand>/state``.

    ``velocity`` and ``effort`` are either parallel to ``names`` or empty (not measured).
    ``names`` is empty only while the HAL has never read the hand (``faults`` says why).
    """

    hand: KeyChunk
    seq: Count
    stamp_ns: StampNs
    names: list[JointName]
    position: list[Finite]
    velocity: list[Finite] = []
    effort: list[Finite] = []
    faults: list[Fault] = []
    stalled: list[JointName] = []  # joints blocked (by an object or another finger)
    blocked_by: list[BlockedBy] = []  # parallel to `stalled` when the HAL knows what blocks each joint
    contact_force: dict[str, float] = {}  # finger -> contact normal force on its fingertip, N (where measured)

    def __post_init__(self) -> None:
        n = len(self.names)
        if (len(self.position) == n and len(self.velocity) in (0, n) and len(self.effort) in (0, n)
                and not self.stalled and not self.blocked_by and len(set(self.names)) == n):
            return  # the usual state, checked in a few C calls: it arrives hundreds of times a second per hand
        _check_parallel(
            self.names,
            position=self.position,
            velocity=self.velocity or None,
            effort=self.effort or None,
        )
        unknown = set(self.stalled) - set(self.names) if self.stalled else ()
        if unknown:
            raise ValueError(f"`stalled` names unknown joints {sorted(unknown)}")
        if self.blocked_by and len(self.blocked_by) != len(self.stalled):
            raise ValueError(f"`blocked_by` has {len(self.blocked_by)} values for {len(self.stalled)} stalled joints")


class JointSetpoint(Message):
    """Published by the commander on ``<hand>/setpoint``: references for some or all joints.

    ``velocity`` is a signed feed-forward velocity, ``max_effort`` a non-negative effort limit;
    both parallel to ``names`` when given. ``goal_id`` is None for references not tied to a goal.
    """

    hand: KeyChunk
    seq: Count
    stamp_ns: StampNs
    names: list[JointName]
    position: list[float]
    goal_id: KeyChunk | None = None
    velocity: list[float] | None = None
    max_effort: list[NonNegative] | None = None
    # The goal's speed limit per joint (rad/s or m/s), for hardware that takes a speed with each position
    # (a Robotiq 2F's rSP); None: the joint limits.
    max_velocity: list[NonNegative] | None = None

    def __post_init__(self) -> None:
        _check_parallel(self.names, position=self.position, velocity=self.velocity, max_effort=self.max_effort,
                        max_velocity=self.max_velocity)
        _check_finite(position=self.position, velocity=self.velocity, max_effort=self.max_effort,
                      max_velocity=self.max_velocity)


# --------------------------------------------------------------------------- goals


class OnStall(enum.StrEnum):
    """What the commander does when the hand stalls before reaching the target."""

    SUCCEED = "succeed"  # finish the goal as holding_object (the usual grasp outcome)
    ABORT = "abort"  # finish the goal as stalled
    HOLD = "hold"  # keep squeezing toward the target until cancelled, preempted or the deadline


class GraspGoal(Message):
    """Request of ``<hand>/rpc/grasp``. Exactly one of ``closure`` (percent) or ``aperture``
    (tip-tip distance in metres, for pinches) is given; a timed action needs neither (its steps carry
    their closures; a closure then scales them)."""

    action: Annotated[str, Meta(min_length=1)]
    elements: list[Annotated[str, Meta(min_length=1)]] = []
    closure: Percent | None = None
    aperture: NonNegative | None = None
    # rad/s or m/s, applied to every joint
    max_velocity: Annotated[float, Meta(ge=MIN_MAX_VELOCITY, le=FLOAT_MAX)] | None = None
    max_effort: Positive | None = None  # N·m or N, applied to every joint
    deadline_s: Positive | None = None  # seconds from acceptance
    on_stall: OnStall = OnStall.SUCCEED

    def __post_init__(self) -> None:
        if self.closure is not None and self.aperture is not None:
            raise ValueError("give exactly one of `closure` or `aperture`, not both (a timed action needs neither)")


class GoalAccepted(Message):
    """Reply of ``<hand>/rpc/grasp``."""

    goal_id: KeyChunk


class CancelRequest(Message):
    """Request of ``<hand>/rpc/cancel``; ``goal_id`` None cancels whatever goal is running."""

    goal_id: KeyChunk | None = None


class GoalFeedback(Message):
    """Published on ``<hand>/goal/<id>/feedback`` while a goal runs."""

    goal_id: KeyChunk
    stamp_ns: StampNs
    progress: Percent
    phase: str | None = None  # step name of a timed action
    positions: dict[str, Finite] = {}


class GoalStatus(enum.StrEnum):
    SUCCEEDED = "succeeded"
    HOLDING_OBJECT = "holding_object"  # stalled on an object, which counts as success
    STALLED = "stalled"  # stalled with on_stall=abort
    ABORTED = "aborted"  # the HAL faulted or vanished
    CANCELLED = "cancelled"
    PREEMPTED = "preempted"  # a newer goal on the same hand took over
    DEADLINE_EXCEEDED = "deadline_exceeded"
    REJECTED = "rejected"


class PhaseResult(Message):
    """How one phase of a timed action went (a plain goal has a single phase)."""

    action: str
    elements: list[str]
    closure: Finite
    status: GoalStatus
    started_ns: StampNs = 0  # wall clock when its motion began (after wait_before); 0 if it never began
    finished_ns: StampNs = 0


class GoalResult(Message):
    """Published (latched) on ``<hand>/goal/<id>/result`` once per goal.

    ``error`` is target minus measured position per joint at the end.
    """

    goal_id: KeyChunk
    stamp_ns: StampNs
    status: GoalStatus
    reason: str = ""
    positions: dict[str, Finite] = {}
    efforts: dict[str, Finite] = {}
    error: dict[str, Finite] = {}
    phases: list[PhaseResult] = []
    aperture: NonNegative | None = None  # m: tip-tip distance reached, for a goal given by aperture


# --------------------------------------------------------------------------- HAL description


class HalInfo(Message):
    """Reply of the ``<hand>/hal/info`` queryable every HAL answers: what drives the hand.

    ``kind`` names the HAL implementation (``dummy``, ``heri``, ...); ``rate_hz`` is the nominal
    loop rate (the measured one is the rate of ``<hand>/state``); ``joints`` the commanded joints.
    ``session`` is the Zenoh id of the HAL's session: hands that share one are reached over one
    link, so a commander can send them their set-points in one batch.
    """

    hand: KeyChunk
    kind: KeyChunk
    rate_hz: Positive
    joints: list[JointName]
    session: str | None = None


# --------------------------------------------------------------------------- commander journal (a file)


class JournalEntry(Message):
    """A goal the commander accepted and had not ended yet."""

    hand: KeyChunk
    goal_id: KeyChunk
    accepted_ns: StampNs  # wall clock


class GoalJournal(Message):
    """The commander's journal file: the goals it runs, so that a commander restarted after a crash ends them."""

    goals: list[JournalEntry] = []


MESSAGE_TYPES: list[type[Message]] = [
    ErrorReply,
    Fault,
    HandState,
    JointSetpoint,
    GraspGoal,
    GoalAccepted,
    CancelRequest,
    GoalFeedback,
    GoalResult,
    HalInfo,
    PhaseResult,
    GoalJournal,
]

# --------------------------------------------------------------------------- codecs

# Encoders are stateless and thread-safe; reusing one avoids per-message setup.
MSGPACK_ENCODER = msgspec.msgpack.Encoder()
JSON_ENCODER = msgspec.json.Encoder()

T = TypeVar("T")


def _msgpack_decoder(type_: Any) -> msgspec.msgpack.Decoder[Any]:
    """The shared msgpack decoder for ``type_`` (built once per type)."""
    return msgspec.msgpack.Decoder(type_)


def _json_decoder(type_: Any) -> msgspec.json.Decoder[Any]:
    """The shared JSON decoder for ``type_`` (built once per type)."""
    return msgspec.json.Decoder(type_)


# Typed as plain callables: a cache wrapper's own signature would want every type to be Hashable.
msgpack_decoder: Callable[[Any], msgspec.msgpack.Decoder[Any]] = cache(_msgpack_decoder)
json_decoder: Callable[[Any], msgspec.json.Decoder[Any]] = cache(_json_decoder)


def encode(msg: Any) -> bytes:
    """msgpack-encode a message (the default wire format)."""
    return MSGPACK_ENCODER.encode(msg)


def decode(data: bytes | bytearray | memoryview, type_: type[T]) -> T:
    """msgpack-decode and validate; raises ``msgspec.DecodeError`` / ``msgspec.ValidationError``."""
    result: T = msgpack_decoder(type_).decode(data)
    return result
