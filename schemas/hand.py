"""HandInfo: what a hand is (published latched on `zee/<hand>/model`)."""

from __future__ import annotations

from typing import Literal

import msgspec

from schemas.messages import Finite

JointType = Literal["revolute", "prismatic", "continuous"]
JointKind = Literal["actuated", "mimic", "passive", "outside"]

# The limits of a joint whose description gives no velocity or effort, or 0 (common in real URDFs for
# "unknown"): the model uses these, so the commander, the HALs and the dummy's actuators all move it alike.
DEFAULT_VELOCITY = 1.0  # rad/s or m/s
DEFAULT_EFFORT = 1.0  # N·m or N


class MimicInfo(msgspec.Struct, forbid_unknown_fields=True):
    """How a mimic joint follows its (flattened) actuated leader."""

    leader: str
    multiplier: Finite | None = None  # set when the whole chain is linear
    offset: Finite | None = None
    expressions: list[str] = []  # non-linear `nlFunPos` steps, leader first


class JointInfo(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    type: JointType
    kind: JointKind  # outside: upstream of the palm, held open
    lower: Finite
    upper: Finite
    velocity: Finite
    effort: Finite
    open: Finite
    closed: Finite
    mimic: MimicInfo | None = None


class FingerInfo(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    base_link: str
    tip_link: str
    fingertip: str
    chain: list[str]
    actuated: list[str]  # actuated joints that move this finger's tip


class HandInfo(msgspec.Struct, forbid_unknown_fields=True):
    hand: str
    robot: str
    urdf_sha256: str
    srdf_sha256: str
    joints: list[JointInfo]
    actuated: list[str]
    fingers: list[FingerInfo]
    joint_tips: dict[str, list[str]]
    palm: str = ""  # the link the fingers branch from; moving joints not below it are `outside`
    end_effector: str = ""  # the SRDF end effector the fingers come from ("" when inferred or none)
