"""A simulated hand for any URDF: velocity-limited actuators, mimic expansion and simulated contact.

Each step moves every actuator towards its reference at most at its velocity limit. A move that would push
two fingertips into each other, or any finger link into the optional virtual object, by more than
PENETRATION_ALLOWED is refused for the actuators that cause it: they stop there, are reported stalled
(with what blocks them: the object or another finger), and their effort rises with the reference error (a
spring of the actuator's effort limit per tenth of its range), capped by the joint's effort limit and the
set-point's max effort. Between a mesh and a primitive shape coal takes no negative margin, so such pairs block
from the first touch. Mimic followers are clamped to their own limits. A frozen actuator (a simulated motor
fault) never moves and pushes with no effort.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from zee.model.hand import HandModel

PENETRATION_ALLOWED = 5e-4  # m: tips pinched "until they touch" may meet; deeper overlap is blocked


@dataclass(frozen=True)
class VirtualObject:
    """A sphere (size = radius) or box (size = x, y, z) fixed in the hand's root frame."""

    kind: str
    size: tuple[float, ...]
    position: tuple[float, float, float]

    @classmethod
    def parse(cls, text: str) -> VirtualObject:
        """`sphere,R,X,Y,Z` or `box,SX,SY,SZ,X,Y,Z` (metres, hand root frame)."""
        kind, *numbers = text.split(",")
        try:
            values = [float(v) for v in numbers]
        except ValueError:
            raise ValueError(f"object '{text}': sizes and position must be numbers") from None
        expected = {"sphere": 4, "box": 6}.get(kind)
        if expected is None or len(values) != expected:
            raise ValueError(f"object '{text}': use sphere,R,X,Y,Z or box,SX,SY,SZ,X,Y,Z")
        if any(v <= 0 or not math.isfinite(v) for v in values[: expected - 3]):
            raise ValueError(f"object '{text}': sizes must be positive")
        return cls(kind, tuple(values[: expected - 3]), (values[-3], values[-2], values[-1]))

    def geometry(self) -> coal.CollisionGeometry:
        return coal.Sphere(self.size[0]) if self.kind == "sphere" else coal.Box(*self.size)


class DummyHand:
    """Kinematic simulation of one hand; `step` advances it by `dt` seconds towards the references."""

    def __init__(self, hand: HandModel, obstacle: VirtualObject | None = None, frozen: Collection[str] = ()) -> None:
        unknown = sorted(set(frozen) - set(hand.actuated))
        if unknown:
            raise ValueError(f"cannot freeze {', '.join(unknown)}: not actuated joints of {hand.name}")
        self.hand = hand
        self.q = hand.open_q.copy()
        self.velocity = np.zeros_like(self.q)
        self.effort = np.zeros_like(self.q)
        self.stalled: list[str] = []  # actuators blocked by contact in the last step ...
        self.blocked_by: list[str] = []  # ... and what blocks each: "object" or "finger"
        # Actuators that do not move whatever their reference (a simulated motor fault: no contact, no effort).
        self.frozen = np.array([n in frozen for n in hand.actuated], dtype=bool)
        self.velocity_limit = np.array([hand.joint[n].velocity for n in hand.actuated])
        self.effort_limit = np.array([hand.joint[n].effort for n in hand.actuated])
        self.stiffness = self.effort_limit / np.maximum(0.1 * (hand.upper - hand.lower), 1e-6)
        self.names = [j.name for j in hand.joints]
        self._joint_lower = np.array([j.lower for j in hand.joints])
        self._joint_upper = np.array([j.upper for j in hand.joints])
        self._actuated_slots = [self.names.index(n) for n in hand.actuated]
        # The move that was entirely blocked last step: pushing the same way from the same pose is
        # blocked again, so holding an object costs no collision query (on mesh hands those cost ms).
        self._blocked_move: np.ndarray | None = None
        self._build_contact_model(obstacle)

    def _build_contact_model(self, obstacle: VirtualObject | None) -> None:
        hand = self.hand
        self.geom = pin.GeometryModel()
        for obj in hand.geom.geometryObjects:
            self.geom.addGeometryObject(obj)
        tips = {f.name: f.geometries for f in hand.fingers}
        names = sorted(tips)
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                for i in tips[names[a]]:
                    for j in tips[names[b]]:
                        self.geom.addCollisionPair(pin.CollisionPair(i, j))
        if obstacle is not None:
            placement = pin.SE3(np.eye(3), np.array(obstacle.position))
            body = pin.GeometryObject("virtual_object", 0, 0, placement, obstacle.geometry())
            index = self.geom.addGeometryObject(body)
            moving = [i for i, g in enumerate(hand.geom.geometryObjects) if g.parentJoint != 0]
            for i in moving:
                self.geom.addCollisionPair(pin.CollisionPair(i, index))
        self.data = hand.model.createData()
        self.geom_data = pin.GeometryData(self.geom)
        objects = self.geom.geometryObjects
        for pair, request in zip(self.geom.collisionPairs, self.geom_data.collisionRequests, strict=True):
            meshes = [isinstance(objects[i].geometry, coal.BVHModelBase) for i in (pair.first, pair.second)]
            # Only overlaps deeper than the allowance count. coal refuses a negative margin between a mesh and
            # a primitive (a fingertip of a mesh and boxes, an object against a mesh finger): those pairs
            # count from the first touch.
            request.security_margin = 0.0 if meshes[0] != meshes[1] else -PENETRATION_ALLOWED
        self.tip_pairs = {k for k, pair in enumerate(self.geom.collisionPairs)
                          if self.geom.geometryObjects[pair.second].name != "virtual_object"}
        self._pairs_of = self._pairs_moved_by_each_actuator()
        self._colliding = self._collisions(self.q)

    def _pairs_moved_by_each_actuator(self) -> list[list[int]]:
        """Per actuator, the collision pairs with a geometry it moves (through its subtree and its followers):
        moving that actuator alone can change no other pair. Found by moving it from a few poses."""
        hand = self.hand
        poses = [hand.open_q, 0.5 * (hand.lower + hand.upper), hand.lower + 0.1 * (hand.upper - hand.lower)]
        pairs = self.geom.collisionPairs
        moved_by: list[list[int]] = []
        for i in range(len(hand.actuated)):
            moved: set[int] = set()
            for pose in poses:
                base = self._placements(pose)
                other = pose.copy()
                step = 1e-3 * max(hand.upper[i] - hand.lower[i], 1e-3)
                other[i] = pose[i] + step if pose[i] + step <= hand.upper[i] else pose[i] - step
                after = self._placements(other)
                moved |= {g for g, (a, b) in enumerate(zip(base, after, strict=True)) if not a.isApprox(b, 1e-12)}
            moved_by.append([k for k, pair in enumerate(pairs) if pair.first in moved or pair.second in moved])
        return moved_by

    def _placements(self, q_act: np.ndarray) -> list[pin.SE3]:
        q = self.hand.pin_configuration(self.full_positions(q_act))
        pin.updateGeometryPlacements(self.hand.model, self.data, self.geom, self.geom_data, q)
        return [pin.SE3(m) for m in self.geom_data.oMg]

    def full_positions(self, q_act: np.ndarray) -> np.ndarray:
        """Every joint's position, mimic followers clamped to their own limits (as a real linkage stops)."""
        return np.clip(self.hand.full_positions(q_act), self._joint_lower, self._joint_upper)

    def _collisions(self, q_act: np.ndarray) -> set[int]:
        q = self.hand.pin_configuration(self.full_positions(q_act))
        pin.computeCollisions(self.hand.model, self.data, self.geom, self.geom_data, q, False)
        return {k for k, r in enumerate(self.geom_data.collisionResults) if r.isCollision()}

    def _new_contacts(self, q_act: np.ndarray, actuator: int | None = None) -> set[int]:
        """The contacts (collision pair indices) at ``q_act`` that are not there now: a pose is allowed
        when it creates none. With ``actuator``: ``q_act`` differs from an allowed pose in that actuator only,
        so only the pairs it moves are queried (on a mesh hand each query costs milliseconds)."""
        if actuator is None:
            return self._collisions(q_act) - self._colliding
        q = self.hand.pin_configuration(self.full_positions(q_act))
        pin.updateGeometryPlacements(self.hand.model, self.data, self.geom, self.geom_data, q)
        return {k for k in self._pairs_of[actuator]
                if k not in self._colliding and pin.computeCollision(self.geom, self.geom_data, k)}

    def step(self, reference: np.ndarray, dt: float, max_effort: np.ndarray | None = None) -> None:
        reference = np.clip(reference, self.hand.lower, self.hand.upper)
        move = np.clip(reference - self.q, -self.velocity_limit * dt, self.velocity_limit * dt)
        move[self.frozen] = 0.0
        candidate = self.q + move
        blocked = np.zeros(len(self.q), dtype=bool)
        if self._blocked_move is not None and np.array_equal(move, self._blocked_move):
            candidate, blocked = self.q.copy(), move != 0
            by = dict(zip(self.stalled, self.blocked_by, strict=True))  # the same contacts as last step
        elif np.any(move) and self._new_contacts(candidate):
            # Move the actuators one at a time; those whose own move makes contact stay where they are.
            candidate, by = self.q.copy(), {}
            for i in np.flatnonzero(move):
                candidate[i] += move[i]
                new = self._new_contacts(candidate, int(i))
                if new:
                    candidate[i] = self.q[i]
                    blocked[i] = True
                    by[self.hand.actuated[i]] = "finger" if new <= self.tip_pairs else "object"
        moved = not np.array_equal(candidate, self.q)
        self._blocked_move = move if np.any(move) and not moved else None
        self.velocity = (candidate - self.q) / dt if dt > 0 else np.zeros_like(self.q)
        self.q = candidate
        if moved:
            self._colliding = self._collisions(self.q)
        limit = self.effort_limit if max_effort is None else np.minimum(self.effort_limit, max_effort)
        self.effort = np.clip(self.stiffness * (reference - self.q), -limit, limit)
        self.effort[self.frozen] = 0.0
        self.stalled = [self.hand.actuated[i] for i in np.flatnonzero(blocked)]
        self.blocked_by = [by[n] for n in self.stalled]

    def joint_state(self) -> tuple[list[str], list[float], list[float], list[float]]:
        """Names, positions, velocities and efforts of every non-fixed joint (mimics expanded)."""
        full = self.full_positions(self.q)
        velocity = self.hand.coupling_jacobian(self.q) @ self.velocity
        velocity[(full <= self._joint_lower) & (velocity < 0) | (full >= self._joint_upper) & (velocity > 0)] = 0.0
        effort = np.zeros(len(full))
        effort[self._actuated_slots] = self.effort
        return list(self.names), full.tolist(), velocity.tolist(), effort.tolist()
