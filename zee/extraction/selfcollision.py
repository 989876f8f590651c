"""Self-collision of a hand: which link pairs may not interpenetrate, how deep they do, and its gradient.

Checked pairs are the model's collision pairs (adjacent links and SRDF `disable_collisions` excepted), less
those that already overlap by more than half the contact tolerance at the open pose: they touch by design
(as MoveIt disables pairs in collision at the default pose), and so do the links fixed to either of them.

Depth comes from coal's signed distance on convex shapes: primitives as they are, meshes by their convex
hulls (coal gives a penetration depth for convex pairs, none for mesh–mesh). A hull may overlap where a
concave mesh does not, so where a pair with a mesh overlaps on hulls the exact meshes decide: no collision
means no overlap, and meshes that come apart when one moves by the allowed depth along their contact
normal are no deeper than that.
A path check first drops the pairs whose bounding spheres are farther apart than the path can move them
(a swept test); at each pose a bounding-sphere test skips pairs that are far apart, and a clearance
certificate (clearance.py) pairs that an earlier measurement shows cannot block yet: the room a pair has
before it can block (its hull distance plus half the tolerance, or the distance of meshes found apart)
shrinks by no more than the motion since, as a signed distance of convex shapes changes by no more than
their points move. A pair blocks a motion when it overlaps by more than half the tolerance: the half left
keeps every stored pose inside the tolerance.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import coal
import numpy as np

from zee.extraction.clearance import SLACK, Clearance
from zee.extraction.geometry import TipGeometry, Witness, convex

PATH_SAMPLES = 20  # intervals along open → pose when a path is checked (21 poses)
BISECTIONS = 12
VERDICT_POSES = 20_000  # poses whose pair verdicts are kept (a few hundred bytes each)

Pair = tuple[int, int]


@dataclass(frozen=True)
class Block:
    """A pair of links that stops a motion, and where."""

    links: tuple[str, str]
    depth: float  # m
    closure: float | None  # fraction of the open → pose path where it blocks (first, on a checked path), if on one
    pair: Pair  # the geometry pair

    def describe(self) -> str:
        where = "" if self.closure is None else f" at {100 * self.closure:.0f} % of the way"
        return f"{self.links[0]} would enter {self.links[1]}{where}"


class SelfCollision:
    """The checked link pairs of a hand, measured on the shapes posed by a (hull) TipGeometry."""

    def __init__(self, posed: TipGeometry) -> None:
        self.posed = posed
        hand = posed.hand
        self.tolerance = posed.tolerance
        objects = hand.geom.geometryObjects
        self.link = [hand.model.frames[g.parentFrame].name for g in objects]
        self.exact = [g.geometry for g in objects]
        self.shape = [convex(g) for g in self.exact]
        self.is_mesh = [isinstance(g, coal.BVHModelBase) for g in self.exact]
        for g in self.exact:
            g.computeLocalAABB()
        self.center = np.array([g.aabb_center for g in self.exact]).reshape(-1, 3)
        self.radius = np.array([g.aabb_radius for g in self.exact])
        self.clearance = Clearance(hand)
        self._distance_request = coal.DistanceRequest()
        # World centres of the bounding spheres at the posed configuration (generation), placed when first used.
        self._centres, self._placed, self._centres_at = np.zeros((len(objects), 3)), np.zeros(len(objects), bool), -1
        self._pair_arrays: dict[tuple[Pair, ...], tuple[np.ndarray, list[int], np.ndarray]] = {}
        self._last_pairs: tuple[list[Pair] | None, tuple[np.ndarray, list[int], np.ndarray] | None] = (None, None)
        self._collision_request = coal.CollisionRequest()
        self._contact_request = coal.CollisionRequest()
        self._contact_request.num_max_contacts = 16
        self._hull_request = coal.CollisionRequest()  # with contacts: coal 3.0.3 box–box misses some without
        self._meshes_met: set[Pair] = set()  # mesh pairs whose exact shapes collided when last measured
        self._separated_by: dict[Pair, int] = {}  # mesh pairs: the mesh that, against the other's hull, was apart
        self._mesh_depths: dict[tuple[Pair, float, bytes, bytes], float] = {}
        self._verdicts: dict[bytes, dict[Pair, float | None]] = {}  # per pose (blocked_at)
        # Pinocchio joints whose motion moves each geometry (its joint and the joint's ancestors).
        self._ancestors = [set(_ancestors(hand.model.parents, g.parentJoint)) for g in objects]
        posed.set_configuration(hand.open_q)
        self.open_depth = {p: self.depth(p) for p in hand.collision_pairs}
        self.touching_by_design = [p for p, d in self.open_depth.items() if d > self.tolerance / 2]
        # Two bodies pinned together by design (a linkage the URDF cut open: a Robotiq 2F-85's inner finger in
        # its inner knuckle) are so with every link fixed to them: the inner finger's pad goes with it.
        body = [g.parentJoint for g in objects]
        pinned = {frozenset((body[a], body[b])) for a, b in self.touching_by_design}
        self.pairs = [p for p in hand.collision_pairs if frozenset((body[p[0]], body[p[1]])) not in pinned]

    # ------------------------------------------------------------------------------------------- pairs

    def relevant(self, actuated: Iterable[str], allowed: Iterable[frozenset[int]] = ()) -> list[Pair]:
        """Checked pairs that these actuated joints (and their mimic followers) move relative to each other,
        less the allowed ones."""
        hand = self.posed.hand
        names = set(actuated)
        names |= {j.name for j in hand.joints if j.coupling is not None and j.coupling.leader in names}
        moving = {hand.model.getJointId(n) for n in names}
        skip = set(allowed)
        return [p for p in self.pairs if frozenset(p) not in skip
                and self._ancestors[p[0]] & moving != self._ancestors[p[1]] & moving]

    def links_of(self, pair: Pair) -> tuple[str, str]:
        return self.link[pair[0]], self.link[pair[1]]

    # --------------------------------------------------------------------------------------- measuring

    def sphere_gaps(self, pairs: list[Pair]) -> np.ndarray:
        """Distance between the pairs' bounding spheres (negative: overlapping) at the current configuration."""
        last, cached = self._last_pairs
        if pairs is not last or cached is None:  # the same list again (a path's samples) needs no hashing
            key = tuple(pairs)
            cached = self._pair_arrays.get(key)
            if cached is None:
                index = np.array(pairs)
                cached = self._pair_arrays[key] = (index, sorted(set(index.ravel().tolist())),
                                                   self.radius[index].sum(axis=1))
            self._last_pairs = (pairs, cached)
        index, used, radii = cached
        if self._centres_at != self.posed.generation:
            self._centres_at, self._placed[:] = self.posed.generation, False
        world, oMg, center, placed = self._centres, self.posed.geom_data.oMg, self.center, self._placed
        for i in used:
            if not placed[i]:
                world[i], placed[i] = oMg[i].act(center[i]), True
        return np.linalg.norm(world[index[:, 0]] - world[index[:, 1]], axis=1) - radii

    def near(self, pairs: list[Pair], margin: float = 0.0) -> list[Pair]:
        """Pairs whose bounding spheres come within `margin` at the current configuration."""
        if not pairs:
            return []
        return [pairs[k] for k in np.flatnonzero(self.sphere_gaps(pairs) < margin)]

    def _hulls_collide(self, pair: Pair) -> bool:
        a, b = pair
        result = coal.CollisionResult()
        self.posed.queries += 1
        tf = self.posed.transform
        return bool(coal.collide(self.shape[a], tf(a), self.shape[b], tf(b), self._hull_request, result))

    def witness(self, pair: Pair) -> Witness:
        a, b = pair
        return self.posed.witness(a, self.shape[a], b, self.shape[b])

    def hull_distance(self, pair: Pair) -> float:
        """Signed distance of the pair's hulls (primitives as they are) at the current configuration."""
        a, b = pair
        return self.posed.signed_distance(a, self.shape[a], b, self.shape[b])

    def depth(self, pair: Pair, at_least: float = 0.0, hull_distance: float | None = None) -> float:
        """How far the pair overlaps (m, ≤ 0 when apart) at the current configuration.

        Convex shapes: coal's signed distance. With a mesh, the hull overlap bounds it from above; when that
        exceeds `at_least`, the exact shapes decide: apart → 0; separated by moving one `at_least` along
        their contact normal → `at_least` (no deeper); else the hull overlap. `hull_distance`: the pair's,
        at this configuration, when already measured."""
        depth = -(self.hull_distance(pair) if hull_distance is None else hull_distance)
        if depth <= at_least or not (self.is_mesh[pair[0]] or self.is_mesh[pair[1]]):
            return depth
        return self._mesh_depth(pair, at_least, depth)

    def _mesh_depth(self, pair: Pair, at_least: float, hull_depth: float) -> float:
        """`depth` of a pair with a mesh whose hulls overlap by more than `at_least`. Remembered by where the
        two shapes are: searches come back to the same relative poses (a hand with one actuator, paths
        shortened and checked again), and the answer there is the same."""
        oMg = self.posed.geom_data.oMg
        key = (pair, at_least, oMg[pair[0]].homogeneous.tobytes(), oMg[pair[1]].homogeneous.tobytes())
        depth = self._mesh_depths.get(key)
        if depth is None:
            depth = self._mesh_depths[key] = self._measure_mesh_depth(pair, at_least, hull_depth)
        return depth

    def _measure_mesh_depth(self, pair: Pair, at_least: float, hull_depth: float) -> float:
        a, b = pair
        tf = self.posed.transform
        # Each mesh against the other's hull first: cheaper, and apart there means apart exactly. A distance
        # rather than a collision test: no dearer, and what it finds certifies the pair for nearby poses.
        # Skipped for a pair whose meshes collided when last measured (resting on each other): the test would
        # only say what the exact one below says, at twice its cost.
        # The direction that separated the pair last time first: the same answer, often one query sooner.
        for mesh, hull in ((b, a), (a, b)) if self._separated_by.get(pair) == b else ((a, b), (b, a)):
            if self.is_mesh[mesh] and pair not in self._meshes_met:
                self.posed.queries += 1
                result = coal.DistanceResult()
                coal.distance(self.exact[mesh], tf(mesh), self.shape[hull], tf(hull), self._distance_request, result)
                if result.min_distance > 0:
                    self.clearance.record(pair, self.posed.full, result.min_distance)
                    self._separated_by[pair] = mesh
                    return 0.0
        result = coal.CollisionResult()
        self.posed.queries += 1
        if not coal.collide(self.exact[a], tf(a), self.exact[b], tf(b), self._contact_request, result):
            self._meshes_met.discard(pair)
            return 0.0
        self._meshes_met.add(pair)
        normal = np.sum([result.getContact(k).normal for k in range(result.numContacts())], axis=0)
        length = float(np.linalg.norm(normal))
        if length < 1e-12:
            return hull_depth
        moved = coal.Transform3s(tf(b))
        moved.setTranslation(tf(b).getTranslation() + at_least * normal / length)
        self.posed.queries += 1
        apart = not coal.collide(self.exact[a], tf(a), self.exact[b], moved, self._collision_request,
                                 coal.CollisionResult())
        if apart:
            return at_least
        return hull_depth

    def deepest(self, pairs: list[Pair], known: dict[Pair, float | None] | None = None) -> tuple[Pair, float] | None:
        """A pair overlapping more than half the tolerance at the current configuration, or None.

        Pairs with room left by an earlier measurement (see `clearance`) are not measured again; every other
        pair's measurement is kept as a certificate. `known`: verdicts at this configuration (the depth of a
        blocking pair, None for one that does not block), used in place of measuring and extended."""
        known = {} if known is None else known
        full, clearance, half = self.posed.full, self.clearance, self.tolerance / 2
        unknown = [p for p in pairs if p not in known]
        near = self.near(unknown)
        rooms = dict(zip(near, clearance.bounds(near, full), strict=True))
        for p in pairs:
            if p in known:
                if (verdict := known[p]) is not None:
                    return p, verdict
                continue
            known[p] = None
            room = rooms.get(p)
            if room is None or room > SLACK:
                continue
            distance = self.hull_distance(p)
            if distance >= -half:  # the hulls, which contain the shapes, overlap by half the tolerance at most
                clearance.record(p, full, distance + half)
                continue
            d = self.depth(p, half, distance)
            if d > half:
                known[p] = d
                return p, d  # the first in pair order: enough to block, and cheaper than the deepest
        return None

    def penalty(self, pairs: list[Pair]) -> tuple[float, list[Witness]]:
        """Σ overlap over pairs (hull depth) at the current configuration, and the witnesses of the overlapping
        ones for its gradient (`penalty_gradient`): zero while every pair is apart, so a search keeps it at
        zero as a constraint."""
        value, witnesses = 0.0, []
        for p in self.near(pairs):
            if not self._hulls_collide(p):
                continue
            w = self.witness(p)
            if w.distance < 0:
                value -= w.distance
                witnesses.append(w)
        return value, witnesses

    def penalty_gradient(self, witnesses: list[Witness]) -> np.ndarray:
        """d penalty / d q_act from its witnesses, at their configuration set again with Jacobians."""
        grad = np.zeros(len(self.posed.hand.actuated))
        for w in witnesses:
            grad -= self.posed.gradient(w)
        return grad

    # ------------------------------------------------------------------------------------------ paths

    def blocked_at(self, q_act: np.ndarray, pairs: list[Pair]) -> tuple[Pair, float] | None:
        """`deepest` at `q_act`. Verdicts are kept per pose: searches check the same poses again (the same
        path for every pair of a one-actuator hand, starts that end on the same joint limits)."""
        known = self._verdicts.get(key := q_act.tobytes())
        if known is None:
            if len(self._verdicts) >= VERDICT_POSES:
                self._verdicts.clear()
            known = self._verdicts[key] = {}
        if known and known.keys() >= set(pairs):
            return next(((p, d) for p in pairs if (d := known[p]) is not None), None)
        self.posed.set_configuration(q_act)
        return self.deepest(pairs, known)

    def free_until(self, start: np.ndarray, pose: np.ndarray, pairs: list[Pair]) -> tuple[float, Block | None]:
        """How far along start → pose (fraction) the hand moves before a pair blocks, bisected; 1.0 if never."""
        pairs = self.swept(start, pose, pairs)
        previous = 0.0
        for k in range(1, PATH_SAMPLES + 1):
            c = k / PATH_SAMPLES
            hit = self.blocked_at(start + c * (pose - start), pairs)
            if hit is None:
                previous = c
                continue
            low, high = previous, c
            for _ in range(BISECTIONS):
                middle = 0.5 * (low + high)
                found = self.blocked_at(start + middle * (pose - start), pairs)
                if found is None:
                    low = middle
                else:
                    high, hit = middle, found
            return low, Block(self.links_of(hit[0]), hit[1], high, hit[0])
        return 1.0, None

    def swept(self, start: np.ndarray, pose: np.ndarray, pairs: list[Pair]) -> list[Pair]:
        """The pairs (in their order) that may come into contact anywhere on start → pose: the others' bounding
        spheres at `start` are farther apart than any point of one can move relative to the other on the way
        (a swept-volume test), so their hulls stay apart and they cannot block there."""
        if not pairs:
            return []
        self.posed.set_configuration(start)
        gap = self.sphere_gaps(pairs)
        before, after = self.posed.hand.full_positions(start), self.posed.hand.full_positions(pose)
        moved = self.clearance.swept(pairs, before, after)
        return [pairs[k] for k in np.flatnonzero(gap <= moved)]

    def stop(self, start: np.ndarray, pose: np.ndarray, pairs: list[Pair]) -> tuple[np.ndarray, Block | None]:
        """The pose where start → pose first blocks (the pose itself when nothing does), and what blocks it.

        The shortened path is checked again at its own samples, so every sample of the stored path is free."""
        block: Block | None = None
        end = pose
        for _ in range(4):
            c, found = self.free_until(start, end, pairs)
            if found is None:
                return end, block
            if block is None:
                block = found
            end = start + c * (end - start)
        return start.copy(), block


def _ancestors(parents: list[int], joint: int) -> list[int]:
    chain = []
    while joint > 0:
        chain.append(joint)
        joint = parents[joint]
    return chain
