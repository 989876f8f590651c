"""An independent self-collision check of extracted actions (not the extractor's search code).

A fresh Pinocchio load of the URDF with its own coal shapes: convex hulls built here for meshes, primitives as
they are. Depth of a pair = minus coal's signed distance of those shapes; for a pair with a mesh, the exact
shapes must also collide (so a concave mesh's hull alone does not count), and a shift of one that separates them
bounds their penetration depth (the shortest tried: a link wedged in a slot of a palm mesh comes free along one
contact's normal, and may meet the slot's other side along the mean of all). The model supplies only what the
description defines: the actuated → full joint map (mimics) and which link pairs are checked (adjacent and
SRDF-disabled pairs excepted). Pairs already overlapping by more than half the tolerance at the open pose are
touching by design and not checked (as MoveIt disables pairs in collision at the default pose), nor are the
links fixed to either of them against each other (a Robotiq 2F-85's pad, fixed to an inner finger pinned in its
inner knuckle). A pair whose
bounding spheres (around each shape's own bounding box, which holds its hull) are apart is apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from zee.model.hand import HandModel

PATH_SAMPLES = 21  # points along open → target, both ends included


@dataclass(frozen=True)
class Overlap:
    links: tuple[str, str]
    depth: float  # metres, > 0 when the shapes interpenetrate
    closure: float  # fraction of the open → target path


class Checker:
    def __init__(self, hand: HandModel) -> None:
        self.hand = hand
        self.model = pin.buildModelFromXML(hand.urdf_xml)
        self.geom = pin.buildGeomFromUrdfString(self.model, hand.urdf_xml, pin.GeometryType.COLLISION)
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.geom)
        self.link = [self.model.frames[g.parentFrame].name for g in self.geom.geometryObjects]
        self.exact = [g.geometry for g in self.geom.geometryObjects]
        self.hull = []
        for g in self.exact:
            if isinstance(g, coal.BVHModelBase):
                g.buildConvexHull(True, "Qt")
                self.hull.append(g.convex)
            else:
                self.hull.append(g)
        own = {frozenset((hand.geom.geometryObjects[a].name, hand.geom.geometryObjects[b].name))
               for a, b in hand.collision_pairs}
        names = [g.name for g in self.geom.geometryObjects]
        self.pairs = [(a, b) for a in range(len(names)) for b in range(a + 1, len(names))
                      if frozenset((names[a], names[b])) in own]
        self.request = coal.DistanceRequest()
        self.request.enable_signed_distance = True
        for g in self.exact:
            g.computeLocalAABB()
        self.centre = [np.array(g.aabb_center) for g in self.exact]
        self.radius = [float(g.aabb_radius) for g in self.exact]
        self._tfs: dict[int, coal.Transform3s] = {}
        self.open_depth = self.depths(hand.open_q, self.pairs)

    def _pose(self, q_act: np.ndarray) -> None:
        q = pin.neutral(self.model)
        for j, value in zip(self.hand.joints, self.hand.full_positions(q_act), strict=True):
            joint = self.model.joints[self.model.getJointId(j.name)]
            if joint.nq == 2:
                q[joint.idx_q], q[joint.idx_q + 1] = np.cos(value), np.sin(value)
            else:
                q[joint.idx_q] = value
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.geom_data, q)
        self._tfs = {}

    def _tf(self, i: int) -> coal.Transform3s:
        if i not in self._tfs:
            m = self.geom_data.oMg[i]
            self._tfs[i] = coal.Transform3s(m.rotation, m.translation)
        return self._tfs[i]

    def sphere_gaps(self, pairs: list[tuple[int, int]]) -> np.ndarray:
        """Distance between each pair's bounding spheres at the last pose: no more than the shapes'."""
        if not pairs:
            return np.zeros(0)
        centres = np.array([m.act(c) for m, c in zip(self.geom_data.oMg, self.centre, strict=True)])
        index = np.array(pairs)
        radius = np.array(self.radius)
        return np.linalg.norm(centres[index[:, 0]] - centres[index[:, 1]], axis=1) - radius[index].sum(axis=1)

    def depth(self, a: int, b: int, tolerance: float = 0.0) -> float:
        """Hull overlap; with a mesh and more than `tolerance` of it, the exact meshes decide: apart → 0; else the
        shortest translation tried that separates them (a quarter, half or all of `tolerance`, along their mean
        contact normal or one contact's), which bounds their penetration depth; none → the hull overlap."""
        result = coal.DistanceResult()
        coal.distance(self.hull[a], self._tf(a), self.hull[b], self._tf(b), self.request, result)
        depth = -result.min_distance
        meshes = isinstance(self.exact[a], coal.BVHModelBase) or isinstance(self.exact[b], coal.BVHModelBase)
        if depth <= tolerance or not meshes:
            return depth
        request = coal.CollisionRequest()
        request.num_max_contacts = 64
        contacts = coal.CollisionResult()
        if not coal.collide(self.exact[a], self._tf(a), self.exact[b], self._tf(b), request, contacts):
            return 0.0
        normals = [np.array(contacts.getContact(k).normal) for k in range(contacts.numContacts())]
        directions: list[np.ndarray] = []
        for n in [np.sum(normals, axis=0), *normals]:  # a wedged link may come free along one contact's normal only
            length = float(np.linalg.norm(n))
            if length > 1e-12 and all(float(d @ n) < 0.99 * length for d in directions):
                directions.append(n / length)
        start = self._tf(b).getTranslation()
        for shift in (tolerance / 4, tolerance / 2, tolerance):
            for n in directions[:9]:
                moved = coal.Transform3s(self._tf(b))
                moved.setTranslation(start + shift * n)
                if not coal.collide(self.exact[a], self._tf(a), self.exact[b], moved, coal.CollisionRequest(),
                                    coal.CollisionResult()):
                    return shift
        return depth

    def distance(self, a: int, b: int) -> float:
        """Signed distance of the exact shapes at the last pose (0 for meshes that overlap)."""
        result = coal.DistanceResult()
        coal.distance(self.exact[a], self._tf(a), self.exact[b], self._tf(b), self.request, result)
        return result.min_distance

    def depths(
        self, q_act: np.ndarray, pairs: list[tuple[int, int]], tolerance: float = 0.0
    ) -> dict[tuple[int, int], float]:
        self._pose(q_act)
        gaps = self.sphere_gaps(pairs)
        return {p: -float(gap) if gap > 0 else self.depth(*p, tolerance) for p, gap in zip(pairs, gaps, strict=True)}

    def overlaps(
        self, targets: dict[str, float], tolerance: float, allowed_links: set[frozenset[str]]
    ) -> list[Overlap]:
        """Pairs deeper than `tolerance` at the target or along the path from open (allowed link pairs excepted)."""
        body = [g.parentJoint for g in self.geom.geometryObjects]  # links fixed together share it
        pinned = {frozenset((body[a], body[b])) for (a, b), d in self.open_depth.items() if d > tolerance / 2}
        checked = [p for p in self.pairs if frozenset((body[p[0]], body[p[1]])) not in pinned
                   and frozenset((self.link[p[0]], self.link[p[1]])) not in allowed_links]
        target = self.hand.open_q.copy()
        for joint, value in targets.items():
            target[self.hand.index(joint)] = value
        found: list[Overlap] = []
        for k in range(PATH_SAMPLES):
            c = k / (PATH_SAMPLES - 1)
            pose = self.hand.open_q + c * (target - self.hand.open_q)
            for p, d in self.depths(pose, checked, tolerance).items():
                if d > tolerance:
                    found.append(Overlap((self.link[p[0]], self.link[p[1]]), d, c))
        return found
