"""The zee key space (DESIGN §7) as code: every key a service, the recorder or a tool uses, and the
message type each published key carries.

``[<prefix>/]<root>/<hand>/...`` with the root ``zee`` by default:

``model`` / ``catalog``            latched  HandInfo / ActionCatalog
``state`` / ``setpoint``           stream   HandState / JointSetpoint
``goal/<id>/request|feedback|result``       GraspGoal / GoalFeedback / GoalResult
``rpc/<name>``                     queryables (:data:`RPC_NAMES`)
``hal/info``                       queryable answering a HalInfo
``alive/<service>``                liveliness tokens
``sim/<name>``                     queryables of a simulated hand (MuJoCo)

Beside the hands, the recorder's own chunks: ``<root>/@recorder/start|stop|status`` (queryables)
and ``<root>/@liveliness`` (the log channel of liveliness changes). ``@`` chunks are verbatim in
Zenoh: no hand id can collide with them.

No Zenoh here: building and parsing keys is pure.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import msgspec

from schemas.catalog import ActionCatalog
from schemas.hand import HandInfo
from schemas.messages import KEY_CHUNK_RE, ErrorCode, GoalFeedback, GoalResult, GraspGoal, HandState, JointSetpoint
from zee.errors import ZeeError

__all__ = [
    "ALIVE",
    "CATALOG",
    "DEFAULT_ROOT",
    "ENV_PREFIX",
    "HAL_INFO",
    "LIVELINESS_CHUNK",
    "MODEL",
    "RECORDER_CHUNK",
    "RPC_NAMES",
    "SETPOINT",
    "STATE",
    "HandKeys",
    "InvalidHandId",
    "InvalidKeyChunk",
    "KeySpace",
    "message_type",
    "validate_chunk",
    "validate_hand_id",
]

DEFAULT_ROOT = "zee"
ENV_PREFIX = "ZEE_PREFIX"  # deployment prefix prepended to the key space (see KeySpace.from_env)

# The chunks after ``<root>/<hand>/``.
MODEL = "model"
CATALOG = "catalog"
STATE = "state"
SETPOINT = "setpoint"
GOAL = "goal"
RPC = "rpc"
ALIVE = "alive"
HAL_INFO = "hal/info"
SIM = "sim"
RPC_NAMES = ("grasp", "cancel", "define", "undefine", "list", "describe")

# The recorder's chunks right after ``<root>/``.
RECORDER_CHUNK = "@recorder"
LIVELINESS_CHUNK = "@liveliness"
RECORDER_RPCS = ("start", "stop", "status")


class InvalidKeyChunk(ZeeError, ValueError):
    """A name that must be exactly one Zenoh key chunk is not (a ValueError too, as it always was)."""

    code = "invalid_name"
    reply_code = ErrorCode.BAD_REQUEST


class InvalidHandId(InvalidKeyChunk):
    code = "invalid_hand_id"


def validate_chunk(value: str, what: str = "name") -> str:
    """Return ``value`` if it is one key chunk (non-empty, no ``/ * $ # ?`` or whitespace)."""
    if not isinstance(value, str) or not KEY_CHUNK_RE.match(value) or len(value) > 128:
        raise InvalidKeyChunk(f"invalid {what} {value!r}: need one key chunk without / * $ # ? or spaces")
    return value


def validate_hand_id(hand: str) -> str:
    """Return ``hand`` if it is a valid hand id, else raise :class:`InvalidHandId`."""
    try:
        return validate_chunk(hand, "hand id")
    except InvalidKeyChunk as e:
        raise InvalidHandId(str(e)) from None


def _validate_prefix(prefix: str) -> str:
    prefix = prefix.strip("/")
    for chunk in prefix.split("/") if prefix else ():
        validate_chunk(chunk, "key prefix chunk")
    return prefix


def alive_suffix(service: str | None = None) -> str:
    """``alive/<service>``, the part of a token key after the hand; ``alive/*`` (every service) for None."""
    return f"{ALIVE}/{'*' if service is None else validate_chunk(service, 'service name')}"


def rpc_suffix(name: str) -> str:
    """``rpc/<name>`` for one of :data:`RPC_NAMES`, the part of a queryable's key after the hand."""
    if name not in RPC_NAMES:
        raise ValueError(f"unknown rpc {name!r}; expected one of {', '.join(RPC_NAMES)}")
    return f"{RPC}/{name}"


def _goal(goal_id: str, what: str) -> str:
    return f"{GOAL}/{validate_chunk(goal_id, 'goal id')}/{what}"


@dataclass(frozen=True)
class HandKeys:
    """Every key of one hand (DESIGN §7). Build through :meth:`KeySpace.hand`."""

    base: str  # "<prefix>/<root>/<hand>"
    hand: str

    @property
    def model(self) -> str:
        return f"{self.base}/{MODEL}"

    @property
    def catalog(self) -> str:
        return f"{self.base}/{CATALOG}"

    @property
    def state(self) -> str:
        return f"{self.base}/{STATE}"

    @property
    def setpoint(self) -> str:
        return f"{self.base}/{SETPOINT}"

    def goal_feedback(self, goal_id: str) -> str:
        return f"{self.base}/{_goal(goal_id, 'feedback')}"

    def goal_request(self, goal_id: str) -> str:
        """Where the commander publishes each accepted goal, so that logs hold what was asked."""
        return f"{self.base}/{_goal(goal_id, 'request')}"

    def goal_result(self, goal_id: str) -> str:
        return f"{self.base}/{_goal(goal_id, 'result')}"

    @property
    def goals(self) -> str:
        """Pattern matching the feedback and result of every goal of this hand."""
        return f"{self.base}/{GOAL}/**"

    @property
    def goal_requests(self) -> str:
        """Pattern matching the request of every goal of this hand."""
        return f"{self.base}/{GOAL}/*/request"

    def rpc(self, name: str) -> str:
        return f"{self.base}/{rpc_suffix(name)}"

    def alive(self, service: str) -> str:
        return f"{self.base}/{alive_suffix(service)}"

    @property
    def alive_any(self) -> str:
        """Pattern matching the liveliness token of every service of this hand."""
        return f"{self.base}/{alive_suffix()}"

    @property
    def hal_info(self) -> str:
        """The queryable every HAL answers with a HalInfo."""
        return f"{self.base}/{HAL_INFO}"

    def sim(self, name: str) -> str:
        """A queryable of a simulated hand (``sim/scene``, ...)."""
        return f"{self.base}/{SIM}/{validate_chunk(name, 'sim queryable')}"

    @property
    def all(self) -> str:
        """Pattern matching every key of this hand."""
        return f"{self.base}/**"


@dataclass(frozen=True)
class KeySpace:
    """The zee key space: ``[<prefix>/]<root>/<hand>/...``."""

    root: str = DEFAULT_ROOT
    prefix: str = ""

    def __post_init__(self) -> None:
        validate_chunk(self.root, "key root")
        object.__setattr__(self, "prefix", _validate_prefix(self.prefix))

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> KeySpace:
        """The key space with the deployment prefix from ``ZEE_PREFIX`` (default none)."""
        env = os.environ if env is None else env
        return cls(prefix=env.get(ENV_PREFIX, ""))

    @classmethod
    def from_base(cls, base: str) -> KeySpace:
        """The space whose :attr:`base` is ``base`` (``site/zee`` -> prefix ``site``, root ``zee``)."""
        prefix, _, root = base.rpartition("/")
        return cls(root=root, prefix=prefix)

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.root}" if self.prefix else self.root

    @property
    def all(self) -> str:
        """Pattern matching every key of the space (the recorder's default subscription)."""
        return f"{self.base}/**"

    def hand(self, hand: str) -> HandKeys:
        return HandKeys(f"{self.base}/{validate_hand_id(hand)}", hand)

    def all_hands(self, suffix: str = "**") -> str:
        """Pattern over every hand, e.g. ``all_hands("alive/hal")`` -> ``zee/*/alive/hal``."""
        return f"{self.base}/*/{suffix}"

    def all_rpc(self, name: str) -> str:
        """Pattern over the ``rpc/<name>`` queryable of every hand (what the commander serves)."""
        return self.all_hands(rpc_suffix(name))

    @property
    def all_goal_results(self) -> str:
        """Pattern over the result of every goal of every hand."""
        return self.all_hands(f"{GOAL}/*/result")

    def all_alive(self, service: str | None = None) -> str:
        """Pattern over the ``service`` token of every hand (None: of every service)."""
        return self.all_hands(alive_suffix(service))

    @property
    def any_alive(self) -> str:
        """Pattern over every liveliness token at any depth of the space (what the recorder records)."""
        return f"{self.base}/**/{ALIVE}/**"

    def recorder(self, what: str) -> str:
        """``<base>/@recorder/<what>``: the recorder's ``start``, ``stop`` and ``status`` queryables."""
        if what not in RECORDER_RPCS:
            raise ValueError(f"unknown recorder query {what!r}; expected one of {', '.join(RECORDER_RPCS)}")
        return f"{self.base}/{RECORDER_CHUNK}/{what}"

    @property
    def recorder_any(self) -> str:
        """Pattern over every recorder queryable."""
        return f"{self.base}/{RECORDER_CHUNK}/**"

    @property
    def liveliness_topic(self) -> str:
        """``<base>/@liveliness``: the log channel of every liveliness change the recorder saw."""
        return f"{self.base}/{LIVELINESS_CHUNK}"

    def split(self, key: str) -> tuple[str, str] | None:
        """``"zee/h1/alive/hal"`` -> ``("h1", "alive/hal")``; None if the key is outside the space."""
        head = self.base + "/"
        if not key.startswith(head):
            return None
        hand, _, rest = key[len(head) :].partition("/")
        return (hand, rest) if hand else None

    def alive_service(self, key: str) -> tuple[str | None, str | None]:
        """``"zee/h1/alive/hal"`` -> ``("h1", "hal")``; None for what is not there."""
        parts = self.split(key)
        if parts is None:
            return None, None
        rest = parts[1].split("/")
        return parts[0], rest[1] if len(rest) == 2 and rest[0] == ALIVE else None


# --------------------------------------------------------------------------- key -> message type

_SUFFIX_TYPES: dict[str, type[msgspec.Struct]] = {
    STATE: HandState,
    SETPOINT: JointSetpoint,
    MODEL: HandInfo,
    CATALOG: ActionCatalog,
}
_GOAL_TYPES: dict[str, type[msgspec.Struct]] = {  # goal/<id>/<what>
    "request": GraspGoal,
    "feedback": GoalFeedback,
    "result": GoalResult,
}
PUBLISHED_TYPES: tuple[type[msgspec.Struct], ...] = (*_SUFFIX_TYPES.values(), *_GOAL_TYPES.values())


def message_type(key: str, space: KeySpace | None = None) -> type[msgspec.Struct] | None:
    """The message type published on ``key`` (DESIGN §7), or None for a key without one."""
    parts = (space or KeySpace()).split(key)
    if parts is None:
        return None
    rest = parts[1]
    known = _SUFFIX_TYPES.get(rest)
    if known is not None:
        return known
    chunks = rest.split("/")
    if len(chunks) == 3 and chunks[0] == GOAL:
        return _GOAL_TYPES.get(chunks[2])
    return None
