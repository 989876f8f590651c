"""Joint roles: does a finger joint flex the finger, or swing it sideways (ab/adduction)?

Rule, from the joint axes in the hand's frame at the open pose: a finger's flexion axis is the axis of its
non-fixed joint nearest the tip (distal phalanges and gripper jaws only flex; that joint may be a mimic).
An actuated revolute joint that moves only this finger flexes it when its axis lies within 45° of the
flexion axis (either sense); otherwise it moves the finger across its flexion plane, towards or away from
its neighbours: ab/adduction (a thumb's opposition included). A joint that acts through mimic followers
is judged by its follower nearest the palm on the finger's chain. Prismatic joints flex (they close a jaw),
and so does a finger's only own actuated joint (nothing else closes it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from zee.model.hand import Finger, HandModel

FLEXION, ABDUCTION = "flexion", "abduction"
MAX_FLEXION_ANGLE = 45.0  # degrees between a flexion joint's axis and the finger's flexion axis


@dataclass(frozen=True)
class JointRole:
    joint: str
    finger: str
    role: str  # FLEXION | ABDUCTION
    angle: float  # degrees between the joint's axis and the finger's flexion axis
    reference: str  # the joint whose axis is the finger's flexion axis

    def describe(self) -> str:
        if self.joint == self.reference:
            return f"{self.role}: the finger's only own joint, or the one nearest the tip (its flexion axis)"
        side = "within" if self.role == FLEXION else "beyond"
        return f"{self.role}: axis {self.angle:.0f}° from {self.reference}'s, {side} {MAX_FLEXION_ANGLE:.0f}°"


class OpenAxes:
    """The hand's joint axes at its open pose, in its root frame (one forward pass shared by every query)."""

    def __init__(self, hand: HandModel) -> None:
        self.hand = hand
        self.data = hand.model.createData()
        pin.computeJointJacobians(hand.model, self.data, hand.pin_configuration(hand.full_positions(hand.open_q)))

    def joint(self, name: str) -> np.ndarray | None:
        """Unit axis of a revolute joint; None for a prismatic one."""
        if self.hand.joint[name].type == "prismatic":
            return None
        model = self.hand.model
        joint_id = model.getJointId(name)
        J = pin.getJointJacobian(model, self.data, joint_id, pin.ReferenceFrame.WORLD)
        w = J[3:, model.joints[joint_id].idx_v]
        return w / np.linalg.norm(w)

    def flexion(self, finger: Finger) -> tuple[str, np.ndarray] | None:
        """The finger's flexion axis and the joint it is taken from; None for a finger of prismatic joints."""
        revolute = [n for n in finger.chain if self.hand.joint[n].type != "prismatic"]
        if not revolute:
            return None
        axis = self.joint(revolute[-1])
        assert axis is not None
        return revolute[-1], axis


def joint_roles(hand: HandModel) -> dict[str, JointRole]:
    """Role of every actuated joint that moves only one finger."""
    axes = OpenAxes(hand)
    roles: dict[str, JointRole] = {}
    for finger in hand.fingers:
        own = [a for a in hand.actuated if hand.joint_tips[a] == (finger.name,)]
        flexion = axes.flexion(finger)
        for name in own:
            on_chain = [n for n in finger.chain if n == name or _leader(hand, n) == name]
            a = axes.joint(on_chain[0]) if on_chain else None
            if a is None or flexion is None or len(own) == 1:
                roles[name] = JointRole(name, finger.name, FLEXION, 0.0, name)
                continue
            reference, ref = flexion
            angle = math.degrees(math.acos(min(1.0, abs(float(a @ ref)))))
            role = FLEXION if angle <= MAX_FLEXION_ANGLE else ABDUCTION
            roles[name] = JointRole(name, finger.name, role, round(angle, 1), reference)
    return roles


def _leader(hand: HandModel, joint: str) -> str | None:
    coupling = hand.joint[joint].coupling
    return None if coupling is None else coupling.leader
