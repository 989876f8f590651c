"""Clearance certificates: a distance measured once bounds the distance of the same pair at other poses.

Two shapes measured `d` apart at one configuration stay apart at any other while no point of one has moved
by `d` relative to the other (distance is 1-Lipschitz in that displacement). A revolute joint turned by Δθ
moves a point at most Δθ times its distance from the joint's origin, a prismatic joint by Δd; joints above
both shapes move them together and do not count. So, per pair, `bound = d − Σ_j w_j·|Δq_j|` over the full
joint vector (mimic followers included, as they are posed), with `w_j` a reach that holds at every
configuration: the lengths of the links between joint j and the shape plus the shape's bounding sphere.

The searches keep their decisions and take this as a shortcut: a pair certified farther apart than a test's
threshold is not measured again (the test could only have said "apart"). Certificates are about the exact
shapes (a mesh's hull contains the mesh, so a hull distance certifies the mesh as well).
"""

from __future__ import annotations

import numpy as np

from zee.model.hand import HandModel

Pair = tuple[int, int]
SLACK = 1e-6  # m: a certified bound must clear a threshold by this much (coal's distances are that exact)
KEPT = 32  # measurements kept per pair: searches come back near earlier poses (paths share their start)


class Clearance:
    """The last measured distances of geometry pairs of one hand, and the motion bound that makes them last."""

    def __init__(self, hand: HandModel) -> None:
        model, objects = hand.model, hand.geom.geometryObjects
        pin_ids = [model.getJointId(j.name) for j in hand.joints]
        column = {pid: k for k, pid in enumerate(pin_ids)}
        prismatic = {column[model.getJointId(j.name)] for j in hand.joints if j.type == "prismatic"}
        # Bound on the distance from each joint's origin to its parent joint's (a prismatic joint adds its travel).
        link = np.zeros(model.njoints)
        for jid in range(1, model.njoints):
            link[jid] = float(np.linalg.norm(model.jointPlacements[jid].translation))
            if column[jid] in prismatic:
                j = hand.joints[column[jid]]
                link[jid] += max(abs(j.lower), abs(j.upper))
        self._chains: list[dict[int, float]] = []  # per geometry: full-joint column -> weight
        for g in objects:
            g.geometry.computeLocalAABB()
            reach = (float(np.linalg.norm(g.placement.translation)) + float(np.linalg.norm(g.geometry.aabb_center))
                     + float(g.geometry.aabb_radius))
            weights: dict[int, float] = {}
            jid = g.parentJoint
            while jid > 0:
                if jid in column:
                    weights[column[jid]] = 1.0 if column[jid] in prismatic else reach
                reach += link[jid]
                jid = model.parents[jid]
            self._chains.append(weights)
        self._joints = len(hand.joints)
        # Followers through a non-linear expression may move non-monotonically along a straight path of
        # their leader: on a path they can be anywhere within their limits.
        self._non_monotone = [k for k, j in enumerate(hand.joints)
                              if j.coupling is not None and j.coupling.linear is None]
        self._lower = np.array([j.lower for j in hand.joints])
        self._upper = np.array([j.upper for j in hand.joints])
        self._reach = np.zeros((len(objects), self._joints))  # per geometry: the weights of its chain, as a row
        for g, weights in enumerate(self._chains):
            for joint_column, weight in weights.items():
                self._reach[g, joint_column] = weight
        self._row: dict[Pair, int] = {}
        self._weights = np.zeros((0, self._joints))  # per row: weight of each joint's change
        self._at = np.zeros((0, KEPT, self._joints))  # per row: joint values of the kept measurements
        self._distance = np.zeros((0, KEPT))  # per row: the measured distances (−inf: none)
        self._next: list[int] = []  # per row: the slot the next measurement replaces

    def motion(self, geometries: list[int], before: np.ndarray, after: np.ndarray) -> float:
        """How far (m) any point of these geometries can move between full joint values `before` and `after`,
        on a motion where each joint goes monotonically from one value to the other (a straight joint-space
        segment, linear mimic followers included)."""
        if not geometries:
            return 0.0
        return float((self._reach[geometries] @ np.abs(after - before)).max())

    def swept(self, pairs: list[Pair], start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """How far (m) any point of one shape of each pair can move relative to the other between full joint
        values `start` and any configuration on the straight actuated-joint path to `end` (both within the
        limits): each joint moves monotonically there, but a non-linear follower anywhere in its limits."""
        change = np.abs(end - start)
        for k in self._non_monotone:
            change[k] = max(self._upper[k] - start[k], start[k] - self._lower[k])
        rows = self._rows(pairs)  # first: it may grow the arrays
        return self._weights[rows] @ change

    def _rows(self, pairs: list[Pair]) -> np.ndarray:
        missing = [p for p in pairs if p not in self._row]
        if missing:
            start = len(self._row)
            weights = np.zeros((len(missing), self._joints))
            for k, pair in enumerate(missing):
                self._row[pair] = start + k
                a, b = (self._chains[i] for i in pair)
                for chain, other in ((a, b), (b, a)):
                    for column, weight in chain.items():
                        if column not in other:  # a joint above both moves them together
                            weights[k, column] = weight
            self._weights = np.vstack([self._weights, weights])
            self._at = np.concatenate([self._at, np.zeros((len(missing), KEPT, self._joints))])
            self._distance = np.vstack([self._distance, np.full((len(missing), KEPT), -np.inf)])
            self._next += [0] * len(missing)
        return np.array([self._row[p] for p in pairs], dtype=int)

    def record(self, pair: Pair, full: np.ndarray | None, distance: float) -> None:
        """A measured distance of the exact shapes of `pair` (or a lower bound of it) at joint values `full`
        (None: a pose outside the joint limits, where the prismatic travel bound need not hold). The last
        KEPT measurements of a pair are kept."""
        if full is None or distance <= 0:
            return
        row = int(self._rows([pair])[0])
        slot = self._next[row]
        self._at[row, slot], self._distance[row, slot] = full, distance
        self._next[row] = (slot + 1) % KEPT

    def bounds(self, pairs: list[Pair], full: np.ndarray | None) -> np.ndarray:
        """Lower bounds of the pairs' exact distances at joint values `full` (−inf where never measured)."""
        if full is None or not pairs:
            return np.full(len(pairs), -np.inf)
        rows = self._rows(pairs)
        moved = np.einsum("rkj,rj->rk", np.abs(self._at[rows] - full), self._weights[rows])
        return (self._distance[rows] - moved).max(axis=1)

    def apart(self, pair: Pair, full: np.ndarray | None, threshold: float = 0.0) -> bool:
        """Whether the pair is certified farther apart than `threshold` at `full`."""
        return bool(self.bounds([pair], full)[0] > threshold + SLACK)
