"""Signed fingertip–fingertip distance and its gradient w.r.t. the actuated joints.

coal gives the signed distance, the witness points and the normal; Pinocchio gives the point Jacobians.
The gradient is `n · (J(p2) − J(p1))` mapped through the mimic coupling, so a search can slide the tips
towards each other instead of sampling. Searches use convex hulls of mesh tips (smooth, with a real
penetration depth, about 50× faster than mesh–mesh); final poses are checked on the exact geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import coal
import numpy as np
import pinocchio as pin

from schemas.catalog import DEFAULT_CONTACT_TOLERANCE
from zee.extraction.clearance import SLACK, Clearance
from zee.model.hand import HandModel


@dataclass(frozen=True)
class Witness:
    distance: float  # signed: negative when the tips overlap
    point1: np.ndarray  # on the first finger's tip, world frame
    point2: np.ndarray
    normal: np.ndarray  # from tip 1 towards tip 2
    joint1: int  # Pinocchio joints carrying the two witness geometries
    joint2: int


@dataclass(frozen=True)
class Far:
    """A finger's nearest partner, farther than wanted (`TipGeometry.far_partners`)."""

    fingers: tuple[str, str]
    distance: float
    witness: Witness | None  # measured with it (exact shapes), or None: built when needed


def convex(geometry: coal.CollisionGeometry) -> coal.CollisionGeometry:
    """The shape itself, or the convex hull of a mesh (built once, kept on the mesh)."""
    if not isinstance(geometry, coal.BVHModelBase):
        return geometry
    if geometry.convex is None:
        geometry.buildConvexHull(True, "Qt")
    return geometry.convex


def _skew(r: np.ndarray) -> np.ndarray:
    x, y, z = r.tolist()
    return np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))


class Placements:
    """Where a hand's geometries are at one configuration (Pinocchio data, coal transforms, joint Jacobians),
    shared by the shape sets posed there: setting the configuration they already hold costs nothing."""

    def __init__(self, hand: HandModel) -> None:
        self.hand = hand
        self.data = hand.model.createData()
        self.geom_data = pin.GeometryData(hand.geom)
        self.q_act = np.zeros(len(hand.actuated))
        self.clamp = True
        # Joint values of the current configuration, for clearance certificates (None outside the limits).
        self.full: np.ndarray | None = None
        self.generation = 0  # counts configurations, so that what depends on one can be kept for it
        self._key: tuple[bytes, bool] | None = None
        self._with_jacobians = False
        self._transforms: list[coal.Transform3s | None] = [None] * len(hand.geom.geometryObjects)
        self._joint_jacobians: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._coupling: np.ndarray | None = None

    def set(self, q_act: np.ndarray, clamp: bool = True, jacobians: bool = False) -> None:
        key = (q_act.tobytes(), clamp)
        if key == self._key and (self._with_jacobians or not jacobians):
            return
        self._key, self._with_jacobians = key, jacobians
        self.q_act, self.clamp = q_act.copy(), clamp
        full = self.hand.full_positions(q_act, clamp)
        self.full = full if clamp else None
        q = self.hand.pin_configuration(full)
        if jacobians:
            pin.computeJointJacobians(self.hand.model, self.data, q)
        else:
            pin.forwardKinematics(self.hand.model, self.data, q)
        pin.updateGeometryPlacements(self.hand.model, self.data, self.hand.geom, self.geom_data)
        self._transforms = [None] * len(self._transforms)
        self._joint_jacobians = {}
        self._coupling = None
        self.generation += 1

    def transform(self, index: int) -> coal.Transform3s:
        """coal placement of geometry `index` (made once per configuration)."""
        transform = self._transforms[index]
        if transform is None:
            placement = self.geom_data.oMg[index]
            transform = self._transforms[index] = coal.Transform3s(placement.rotation, placement.translation)
        return transform

    def joint_jacobian(self, joint: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear and angular rows of a joint's Jacobian (world-aligned) and its origin, once per configuration."""
        cached = self._joint_jacobians.get(joint)
        if cached is None:
            model = self.hand.model
            frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            J = pin.getJointJacobian(model, self.data, joint, frame).reshape(6, model.nv)
            cached = self._joint_jacobians[joint] = (J[:3], J[3:], self.data.oMi[joint].translation)
        return cached

    def coupling(self) -> np.ndarray:
        """d full_positions / d q_act at the current configuration."""
        if self._coupling is None:
            self._coupling = self.hand.coupling_jacobian(self.q_act, self.clamp)
        return self._coupling


class TipGeometry:
    """Fingertip shapes of one hand, posed at a configuration by `set_configuration` (on `placements`, which
    other shape sets of the same hand may share)."""

    def __init__(self, hand: HandModel, exact: bool, tolerance: float = DEFAULT_CONTACT_TOLERANCE,
                 placements: Placements | None = None) -> None:
        self.hand = hand
        self.exact = exact
        self.tolerance = tolerance
        self.placements = placements if placements is not None else Placements(hand)
        self.geom_data = self.placements.geom_data
        self._V = hand.velocity_matrix()
        self.shapes: dict[str, list[tuple[int, coal.CollisionGeometry]]] = {}
        for finger in hand.fingers:
            self.shapes[finger.name] = [(i, self._shape(i)) for i in finger.geometries]
        self._request = coal.DistanceRequest()
        self._request.enable_signed_distance = True
        # Keep enable_contact on: coal 3.0.3 box–box collide misses overlaps of a few mm without it.
        self._collision_request = coal.CollisionRequest()
        self._collision_request.security_margin = tolerance
        self.queries = 0
        self.transform = self.placements.transform
        self._joint_of = [g.parentJoint for g in hand.geom.geometryObjects]
        self._hulls = {f: [(i, convex(shape)) for i, shape in shapes] for f, shapes in self.shapes.items()}
        self._clearance = Clearance(hand)  # exact tip distances measured, as certificates

    @property
    def full(self) -> np.ndarray | None:
        """Joint values of the current configuration (None outside the limits)."""
        return self.placements.full

    @property
    def generation(self) -> int:
        return self.placements.generation

    def _shape(self, index: int) -> coal.CollisionGeometry:
        geometry = self.hand.geom.geometryObjects[index].geometry
        return geometry if self.exact else convex(geometry)

    def set_configuration(self, q_act: np.ndarray, clamp: bool = True, jacobians: bool = False) -> None:
        self.placements.set(q_act, clamp, jacobians)

    def witness(self, i: int, shape1: coal.CollisionGeometry, j: int, shape2: coal.CollisionGeometry) -> Witness:
        """Signed distance of geometry i (as shape1) and geometry j (as shape2) at the current configuration."""
        result = coal.DistanceResult()
        coal.distance(shape1, self.transform(i), shape2, self.transform(j), self._request, result)
        self.queries += 1
        p1, p2 = result.getNearestPoint1(), result.getNearestPoint2()  # arrays of their own
        gap = p2 - p1
        length = math.sqrt(gap.dot(gap))  # what np.linalg.norm computes
        # Mesh–mesh results carry no normal; for separated shapes the witness line is the normal.
        normal = gap / length if result.min_distance > 0 and length > 1e-12 else np.array(result.normal)
        return Witness(float(result.min_distance), p1, p2, normal, self._joint_of[i], self._joint_of[j])

    def signed_distance(self, i: int, shape1: coal.CollisionGeometry, j: int, shape2: coal.CollisionGeometry) -> float:
        """`witness(...).distance` alone: the same coal query without building the witness."""
        result = coal.DistanceResult()
        coal.distance(shape1, self.transform(i), shape2, self.transform(j), self._request, result)
        self.queries += 1
        return float(result.min_distance)

    def distance(self, finger1: str, finger2: str) -> Witness:
        """Smallest signed distance between any shape of tip 1 and any shape of tip 2."""
        best: Witness | None = None
        for i, shape1 in self.shapes[finger1]:
            for j, shape2 in self.shapes[finger2]:
                witness = self.witness(i, shape1, j, shape2)
                if best is None or witness.distance < best.distance:
                    best = witness
        assert best is not None, "fingers without tip geometry are filtered out before any distance query"
        return best

    def lower_bound(self, finger1: str, finger2: str) -> float:
        """A lower bound of `distance(finger1, finger2)`: mesh tips measured by their hulls, which contain them
        (a hull–hull distance costs a hundredth of a mesh–mesh one)."""
        best = math.inf
        for i, hull1 in self._hulls[finger1]:
            for j, hull2 in self._hulls[finger2]:
                best = min(best, self.signed_distance(i, hull1, j, hull2))
        return best

    def far_partners(self, fingers: tuple[str, ...], enough: float) -> list[Far]:
        """For each finger whose nearest partner among `fingers` is farther than `enough`, that partner and the
        distance (the first pair in combination order on a tie).

        Exact mesh tips are measured only where they could be nearer than the nearest pair found: not where
        the pair's hull distance, or what an earlier exact distance leaves of it after the motion since
        (clearance.py), exceeds that by more than coal's precision. Hull witnesses are left to `far_witness`."""
        pairs = list(combinations(fingers, 2))
        bounds = {p: self.lower_bound(*p) for p in pairs}  # the distances themselves on hulls
        measured: dict[tuple[str, str], Witness] = {}

        def value(p: tuple[str, str]) -> float:
            if not self.exact:
                return bounds[p]
            if p not in measured:
                measured[p] = self.distance(*p)
                self._remember(p, measured[p].distance)
            return measured[p].distance

        far: list[Far] = []
        for f in fingers:
            best: tuple[float, int, tuple[str, str]] | None = None
            for k, p in sorted(enumerate(p for p in pairs if f in p), key=lambda kp: bounds[kp[1]]):
                if best is not None and (best[0] <= enough or bounds[p] > max(best[0], 0.0) + SLACK):
                    break
                if best is not None and p not in measured and self._certified(p) > max(best[0], 0.0) + SLACK:
                    continue  # exactly farther than the nearest found: cannot be it
                if best is None or (value(p), k) < best[:2]:
                    best = (value(p), k, p)
            assert best is not None
            if best[0] > enough:
                far.append(Far(best[2], best[0], measured.get(best[2])))
        return far

    def far_witness(self, far: Far) -> Witness:
        """The witness of a far partner, at the configuration it was found at (a hull one is measured now)."""
        return far.witness if far.witness is not None else self.distance(*far.fingers)

    def _remember(self, fingers: tuple[str, str], distance: float) -> None:
        """Keep an exact distance of single-shape tips as a certificate for nearby configurations."""
        shapes1, shapes2 = self.shapes[fingers[0]], self.shapes[fingers[1]]
        if len(shapes1) == 1 and len(shapes2) == 1:
            self._clearance.record((shapes1[0][0], shapes2[0][0]), self.full, distance)

    def _certified(self, fingers: tuple[str, str]) -> float:
        """A lower bound of the exact distance of single-shape tips from earlier measurements (−inf: none)."""
        shapes1, shapes2 = self.shapes[fingers[0]], self.shapes[fingers[1]]
        if len(shapes1) != 1 or len(shapes2) != 1:
            return -math.inf
        return float(self._clearance.bounds([(shapes1[0][0], shapes2[0][0])], self.full)[0])

    def hull_contacts(self, finger1: str, finger2: str) -> list[tuple[int, int]]:
        """The shape pairs of two tips (indices into their shapes) whose convex hulls come within the contact
        tolerance: the tips can touch only there. A primitive pair is its own hull: its test is final."""
        request = self._collision_request
        shapes1, shapes2 = self.shapes[finger1], self.shapes[finger2]
        found = []
        for k, (i, hull1) in enumerate(self._hulls[finger1]):
            for m, (j, hull2) in enumerate(self._hulls[finger2]):
                if hull1 is not shapes1[k][1] or hull2 is not shapes2[m][1]:
                    self.queries += 1
                    if not coal.collide(hull1, self.transform(i), hull2, self.transform(j), request,
                                        coal.CollisionResult()):
                        continue
                found.append((k, m))
        return found

    def touching(self, finger1: str, finger2: str, candidates: list[tuple[int, int]] | None = None) -> bool:
        """Whether the tips overlap or are within the contact tolerance: a collision test for primitives (cheaper
        than a distance), a distance for a mesh (see below). Mesh tips are first tested as convex hulls, which
        contain them: hulls apart means meshes apart (`candidates`: `hull_contacts` of the two, when known)."""
        request = self._collision_request
        shapes1, shapes2 = self.shapes[finger1], self.shapes[finger2]
        for k, m in self.hull_contacts(finger1, finger2) if candidates is None else candidates:
            (i, shape1), (j, shape2) = shapes1[k], shapes2[m]
            if isinstance(shape1, coal.BVHModelBase) or isinstance(shape2, coal.BVHModelBase):
                # A distance for a mesh: coal's mesh collision test with a margin took seconds on tips a fraction
                # of a millimetre apart (Unitree's BrainCo fingertips, 2352 triangles each) where this takes 1 ms.
                if self.signed_distance(i, shape1, j, shape2) <= self.tolerance:
                    return True
                continue
            self.queries += 1
            if coal.collide(shape1, self.transform(i), shape2, self.transform(j), request, coal.CollisionResult()):
                return True
        return False

    def gradient(self, witness: Witness) -> np.ndarray:
        """d(distance)/d(q_act) at the configuration last set with `jacobians=True`."""
        placements = self.placements

        def point_jacobian(joint: int, point: np.ndarray) -> np.ndarray:
            linear, angular, origin = placements.joint_jacobian(joint)
            return linear - _skew(point - origin) @ angular

        relative = point_jacobian(witness.joint2, witness.point2) - point_jacobian(witness.joint1, witness.point1)
        dv = witness.normal @ relative
        return (dv @ self._V) @ placements.coupling()
