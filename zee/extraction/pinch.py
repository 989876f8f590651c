"""Deterministic pinch search (DESIGN §3): slide fingertips together along the distance gradient.

For a set of fingers, only the actuated joints that move their tips vary; the rest stay open. From a few
fixed starting points a projected descent (Newton step towards a small penetration, capped, with
backtracking, inside the joint box) minimises the signed tip–tip distance on convex hulls. A pose that
reaches contact is then refined on the exact geometry: the first contact along the straight joint-space
path from the open pose, found by scanning and bisection, so 100 % closure means "tips just touching".

Self-collision is a constraint of the search, not a check afterwards: every other link pair the search
moves adds its hull overlap (with its gradient) to the objective as an exact penalty, so the descent slides
around the rest of the hand; a pose whose path from open still has a pair overlapping is not taken, and the
pair is kept in `blocked` to explain a rejection. Among the tips of a multi-pinch, every pair is such a
constraint too: the tips touch, none deeper in another than the tolerance.

(About 440 lines: one search, whose descents, contact scans and block checks share its placements and
caches; the geometry and the clearance checks are modules of their own.)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from zee.extraction.clearance import Clearance
from zee.extraction.geometry import DEFAULT_CONTACT_TOLERANCE, TipGeometry, Witness
from zee.extraction.selfcollision import Block, Pair, SelfCollision
from zee.model.hand import HandModel

PENETRATION_TARGET = 1e-3  # the search aims 1 mm into contact, so a found contact is unambiguous
MAX_STEP = 0.5  # rad (or m) per descent step
MAX_ITERATIONS = 60
SCAN_STEPS = 20  # samples along open → pose before bisection
# The first contact is bisected until no point of a tip can move more than this between the two poses that
# bracket it (a bound from the joint motion, clearance.py): 0.01 mm, a fiftieth of the default contact
# tolerance and far below any hand's encoder resolution. Finer would only move digits nothing can act on.
CONTACT_RESOLUTION = 1e-5  # m
MAX_BISECTIONS = 40  # a cap that the rule above never reaches on a hand (each bisection halves the bracket)
APERTURE_SAMPLES = 21  # aperture table at 0, 5, …, 100 %
ACTIVE_SET_ROUNDS = 4  # descents per start, each with one more blocking pair as a constraint
PENALTY_WEIGHT = 3.0  # self-collision overlap against tip distance: large enough to be an exact penalty


@dataclass(frozen=True)
class Evaluation:
    """An objective's value at a point and its gradient there, computed on demand (call it before evaluating
    anywhere else): most points a descent tries are rejected on their value, and the gradient with its
    Jacobians costs more than the value."""

    value: float
    gradient: Callable[[], np.ndarray]


Objective = Callable[[np.ndarray, bool], Evaluation]  # (x, clamp) -> the evaluation at x


@dataclass
class Box:
    """The joints a search varies (indices into the actuated vector) and their bounds."""

    joints: list[int]
    lower: np.ndarray
    upper: np.ndarray


@dataclass
class PinchFound:
    kind: str  # "tight" | "loose"
    target: np.ndarray  # full actuated vector (non-involved joints open)
    contacts: list[tuple[tuple[str, str], Witness]]
    open_distance: float
    aperture: tuple[list[float], list[float]] = field(default_factory=lambda: ([], []))


class PinchSearch:
    def __init__(self, hand: HandModel, tolerance: float = DEFAULT_CONTACT_TOLERANCE,
                 self_collision: bool = True, resolution: float = CONTACT_RESOLUTION,
                 lift_prismatic: bool = True) -> None:
        if not resolution > 0:
            raise ValueError(f"contact resolution {resolution} m is not positive")
        self.hand = hand
        self.tolerance = tolerance
        self.resolution = resolution
        self.lift_prismatic = lift_prismatic
        self.hull = TipGeometry(hand, exact=False, tolerance=tolerance)
        self.exact = TipGeometry(hand, exact=True, tolerance=tolerance, placements=self.hull.placements)
        self.collision = SelfCollision(self.hull) if self_collision else None
        self.reach = self.collision.clearance if self.collision is not None else Clearance(hand)
        self.open = hand.open_q.copy()
        self.blocked: Block | None = None  # what stopped the last search that found nothing

    @property
    def queries(self) -> int:
        return self.hull.queries + self.exact.queries

    # ------------------------------------------------------------------------------------ building blocks

    def box(self, fingers: tuple[str, ...], lifted: bool = False) -> Box:
        joints = [self.hand.index(n) for n in self.hand.tips_of(fingers)]
        lower, upper = self.hand.lower[joints].copy(), self.hand.upper[joints].copy()
        if lifted:
            for k, i in enumerate(joints):
                if self.hand.joint[self.hand.actuated[i]].type != "prismatic":
                    lower[k], upper[k] = -math.pi, math.pi  # over a full turn
                elif self.lift_prismatic:
                    # Their travel again on each side: jaws that stop just short of each other would touch.
                    span = upper[k] - lower[k]
                    lower[k], upper[k] = lower[k] - span, upper[k] + span
        return Box(joints, lower, upper)

    def full(self, box: Box, x: np.ndarray) -> np.ndarray:
        q = self.open.copy()
        q[box.joints] = x
        return q

    def starts(self, box: Box, extra: Sequence[np.ndarray] = ()) -> list[np.ndarray]:
        closed = self.hand.closed_q[box.joints]
        x_open = np.clip(self.open[box.joints], box.lower, box.upper)
        mid = 0.5 * (box.lower + box.upper)
        points = [*extra, closed, mid, x_open, box.lower, box.upper]
        unique: list[np.ndarray] = []
        for p in points:
            p = np.clip(p, box.lower, box.upper)
            if not any(np.allclose(p, u) for u in unique):
                unique.append(p)
        return unique

    def constraint_pairs(self, fingers: tuple[str, ...]) -> list[Pair]:
        """Link pairs the search must keep apart: all it moves, less the touching tips of a two-finger pinch."""
        if self.collision is None:
            return []
        allowed: list[frozenset[int]] = []
        if len(fingers) == 2:
            a, b = (self.hand.finger[f].geometries for f in fingers)
            allowed = [frozenset((i, j)) for i in a for j in b]
        return self.collision.relevant(self.hand.tips_of(fingers), allowed)

    def constrained(self, objective: Objective, box: Box, geometry: TipGeometry, pairs: list[Pair]) -> Objective:
        """`objective` plus the weighted overlap of `pairs` (hull shapes, posed by the hull geometry)."""
        if self.collision is None or not pairs:
            return objective
        collision = self.collision

        def constrained(x: np.ndarray, clamp: bool) -> Evaluation:
            inner = objective(x, clamp)
            q = self.full(box, x)
            self.hull.set_configuration(q, clamp)  # where `objective` posed it: the shared placements
            overlap, witnesses = collision.penalty(pairs)

            def gradient() -> np.ndarray:
                grad = inner.gradient()
                self.hull.set_configuration(q, clamp, jacobians=True)
                return grad + PENALTY_WEIGHT * collision.penalty_gradient(witnesses)[box.joints]

            return Evaluation(inner.value + PENALTY_WEIGHT * overlap, gradient)

        return constrained

    def path_blocked(self, pose: np.ndarray, pairs: list[Pair]) -> Block | None:
        """What blocks the straight path open → pose, if anything (kept in `blocked`)."""
        if self.collision is None or not pairs:
            return None
        _, block = self.collision.free_until(self.open, pose, pairs)
        if block is not None:
            self.blocked = block
        return block

    def note_block(self, pose: np.ndarray, pairs: list[Pair]) -> None:
        """Keep in `blocked` the pair pressed together at `pose` (where a constrained descent stopped), if any."""
        if self.collision is None or not pairs or self.blocked is not None:
            return
        self.hull.set_configuration(pose)
        near = [(self.collision.witness(p).distance, p) for p in self.collision.near(pairs, self.tolerance)]
        if near and (closest := min(near))[0] < self.tolerance:
            self.blocked = Block(self.collision.links_of(closest[1]), -closest[0], None, closest[1])

    def pair_objective(self, box: Box, pair: tuple[str, str], geometry: TipGeometry) -> Objective:
        def objective(x: np.ndarray, clamp: bool) -> Evaluation:
            q = self.full(box, x)
            geometry.set_configuration(q, clamp)
            witness = geometry.distance(*pair)

            def gradient() -> np.ndarray:
                geometry.set_configuration(q, clamp, jacobians=True)
                return geometry.gradient(witness)[box.joints]

            return Evaluation(witness.distance, gradient)

        return objective

    def set_objective(self, box: Box, fingers: tuple[str, ...], geometry: TipGeometry) -> Objective:
        """Sum over tips of how far (beyond half the tolerance) each is from its nearest partner: zero when
        every tip touches another. Overlap between the tips is one of the search's constraints."""
        reach = 0.5 * self.tolerance

        def objective(x: np.ndarray, clamp: bool) -> Evaluation:
            q = self.full(box, x)
            geometry.set_configuration(q, clamp)
            far = geometry.far_partners(fingers, reach)
            value = 0.0
            for partner in far:
                value += partner.distance - reach

            def gradient() -> np.ndarray:
                geometry.set_configuration(q, clamp, jacobians=True)
                grad = np.zeros(len(box.joints))
                for partner in far:
                    grad += geometry.gradient(geometry.far_witness(partner))[box.joints]
                return grad

            return Evaluation(value, gradient)

        return objective

    def objective(self, box: Box, fingers: tuple[str, ...], geometry: TipGeometry) -> Objective:
        if len(fingers) == 2:
            return self.pair_objective(box, (fingers[0], fingers[1]), geometry)
        return self.set_objective(box, fingers, geometry)

    @staticmethod
    def descend(
        objective: Objective, x: np.ndarray, box: Box, target: float, clamp: bool = True
    ) -> tuple[np.ndarray, float]:
        """Projected descent of `objective` inside `box` until it is ≤ target or stops improving."""
        first = objective(x, clamp)
        value, grad = first.value, first.gradient()
        for _ in range(MAX_ITERATIONS):
            if value <= target:
                break
            blocked = ((x <= box.lower) & (grad > 0)) | ((x >= box.upper) & (grad < 0))
            g = np.where(blocked, 0.0, grad)
            norm2 = float(g @ g)
            if norm2 < 1e-14:
                break
            step = min((value - target) / norm2, MAX_STEP / math.sqrt(norm2))
            for _ in range(12):
                candidate = np.clip(x - step * g, box.lower, box.upper)
                found = objective(candidate, clamp)
                if found.value < value - 1e-9:
                    new_value, new_grad = found.value, found.gradient()
                    break
                step *= 0.5
            else:
                break
            improvement = value - new_value
            x, value, grad = candidate, new_value, new_grad
            if improvement < 1e-7:
                break
        return x, value

    def exact_distances(self, q: np.ndarray, fingers: tuple[str, ...]) -> dict[tuple[str, str], Witness]:
        self.exact.set_configuration(q)
        return {p: self.exact.distance(*p) for p in combinations(fingers, 2)}

    def all_touch(self, q: np.ndarray, fingers: tuple[str, ...]) -> bool:
        """Whether every tip of `fingers` touches another one of them at `q` (exact geometry).

        The hulls of every pair first: a tip whose hulls meet none of the others' cannot touch, and saying so
        needs no mesh test."""
        self.exact.set_configuration(q)
        candidates = {p: self.exact.hull_contacts(*p) for p in combinations(fingers, 2)}
        if not all(any(c for p, c in candidates.items() if f in p) for f in fingers):
            return False
        touching = {f: False for f in fingers}
        for (a, b), shapes in candidates.items():
            if shapes and not (touching[a] and touching[b]) and self.exact.touching(a, b, shapes):
                touching[a] = touching[b] = True
        return all(touching.values())

    def first_contact(
        self, pose: np.ndarray, fingers: tuple[str, ...], pairs: Sequence[Pair] = ()
    ) -> np.ndarray | None:
        """First pose on the open → `pose` segment where every tip touches another (exact geometry), to within
        `resolution` of tip motion, provided no pair of `pairs` blocks the way there (kept in `blocked` if one
        does)."""
        def at(c: float) -> np.ndarray:
            return self.open + c * (pose - self.open)

        tips = [g for f in fingers for g in self.hand.finger[f].geometries]

        def bracket(low: float, high: float) -> float:
            before, after = self.hand.full_positions(at(low)), self.hand.full_positions(at(high))
            return self.reach.motion(tips, before, after)

        touching = self.first_scan_step(pose, lambda q: self.all_touch(q, fingers))
        if touching is None:
            return None
        low, high = (touching - 1) / SCAN_STEPS, touching / SCAN_STEPS
        # The last pose of the scan before the tips touch lies on the path to the contact too, and is where the
        # links have closed most: blocked there rules the contact out before its bisection.
        if low > 0 and (block := self.blocked_on_the_way(at(low), low, pairs)) is not None:
            self.blocked = block
            return None
        for _ in range(MAX_BISECTIONS):
            if bracket(low, high) <= self.resolution:
                break
            middle = 0.5 * (low + high)
            low, high = (low, middle) if self.all_touch(at(middle), fingers) else (middle, high)
        contact = at(high)
        return None if self.path_blocked(contact, list(pairs)) else contact

    def blocked_before_hulls_touch(self, pose: np.ndarray, fingers: tuple[str, ...], pairs: list[Pair]) -> Block | None:
        """A pair of `pairs` blocked at the last scan pose of open → `pose` before every tip's hull meets another's
        (hull collision tests only: a hundredth of the exact ones)."""
        if not pairs:
            return None

        def hulls_meet(q: np.ndarray) -> bool:
            self.exact.set_configuration(q)
            met = {f for p in combinations(fingers, 2) if self.exact.hull_contacts(*p) for f in p}
            return len(met) == len(fingers)

        meeting = self.first_scan_step(pose, hulls_meet)
        if meeting is None or meeting == 1:
            return None
        low = (meeting - 1) / SCAN_STEPS
        return self.blocked_on_the_way(self.open + low * (pose - self.open), low, pairs)

    def first_scan_step(self, pose: np.ndarray, holds: Callable[[np.ndarray], bool]) -> int | None:
        """The first of the SCAN_STEPS poses of open → `pose` (1 = the first step, SCAN_STEPS = `pose`) where
        `holds`, or None."""
        steps = range(1, SCAN_STEPS + 1)
        return next((k for k in steps if holds(self.open + k / SCAN_STEPS * (pose - self.open))), None)

    def blocked_on_the_way(self, q: np.ndarray, closure: float, pairs: Sequence[Pair]) -> Block | None:
        """The first pair of `pairs` overlapping more than half the tolerance at `q`, `closure` of the way from
        open to the pose tried."""
        if self.collision is None or not pairs:
            return None
        hit = self.collision.blocked_at(q, self.collision.swept(self.open, q, list(pairs)))
        return None if hit is None else Block(self.collision.links_of(hit[0]), hit[1], closure, hit[0])

    def aperture_table(self, target: np.ndarray, pair: tuple[str, str]) -> tuple[list[float], list[float]]:
        closures, apertures, smallest = [], [], math.inf
        for k in range(APERTURE_SAMPLES):
            c = k / (APERTURE_SAMPLES - 1)
            self.exact.set_configuration(self.open + c * (target - self.open))
            smallest = min(smallest, max(self.exact.distance(*pair).distance, 0.0))
            closures.append(100.0 * c)
            apertures.append(smallest)
        return closures, apertures

    # ------------------------------------------------------------------------------------------ searches

    def merged(self, poses: dict[tuple[str, str], np.ndarray]) -> np.ndarray:
        """One pose from several pair poses: each joint takes the mean of the poses whose tips it moves."""
        q = self.open.copy()
        for i, name in enumerate(self.hand.actuated):
            values = [pose[i] for pair, pose in poses.items() if name in self.hand.tips_of(pair)]
            if values:
                q[i] = float(np.mean(values))
        return q

    def initial_constraints(self, fingers: tuple[str, ...], pairs: list[Pair]) -> list[Pair]:
        """Constraints active from the start: between convex tips of a multi-pinch (they must not sink in).
        Mesh tips are left to the path check: a hull constraint would hold concave tips apart."""
        if len(fingers) == 2 or self.collision is None:
            return []
        tips = {i for f in fingers for i in self.hand.finger[f].geometries}
        mesh = self.collision.is_mesh
        return [p for p in pairs if p[0] in tips and p[1] in tips and not (mesh[p[0]] or mesh[p[1]])]

    def concave_tip_pairs(self, fingers: tuple[str, ...], pairs: list[Pair]) -> set[Pair]:
        """Pairs between tips of a multi-pinch with a mesh: never a constraint, as a hull constraint would hold
        concave tips apart that must touch. One that blocks the way ends the start: the descent could only
        run again with the same objective and constraints to the same pose."""
        if len(fingers) == 2 or self.collision is None:
            return set()
        tips = {i for f in fingers for i in self.hand.finger[f].geometries}
        mesh = self.collision.is_mesh
        return {p for p in pairs if p[0] in tips and p[1] in tips and (mesh[p[0]] or mesh[p[1]])}

    def tight(self, fingers: tuple[str, ...], extra_starts: Sequence[np.ndarray] = ()) -> np.ndarray | None:
        """A pose where the tips of `fingers` touch within limits (each tip touching another), or None.

        Hull descent first; where the hulls meet but the exact shapes do not (concave tips), the descent
        goes on with the exact shapes from there. Self-collision constraints form an active set: a pair that
        blocks the way to a found pose joins the constraints and the descent runs again from the same start.
        Blocks are looked for where they are cheapest first: at the last scan pose before the tips touch (before
        an exact descent: before their hulls touch), where the links on the way have closed most."""
        box = self.box(fingers)
        pairs = self.constraint_pairs(fingers)
        target = -PENETRATION_TARGET if len(fingers) == 2 else 0.0
        accept = self.tolerance  # on hulls; the exact shapes decide next
        self.blocked = None
        # A multi-pinch starts only from its pairs' contact poses (and their merge): the generic corners
        # rarely bring three tips together and cost most of the search.
        starts = [x[box.joints] for x in extra_starts] if extra_starts else self.starts(box)
        held_apart = self.concave_tip_pairs(fingers, pairs)
        tips = {i for f in fingers for i in self.hand.finger[f].geometries}
        links = [p for p in pairs if not (p[0] in tips and p[1] in tips)]
        for start in starts:
            active = self.initial_constraints(fingers, pairs)
            for _ in range(ACTIVE_SET_ROUNDS if len(fingers) == 2 else 2):
                hull = self.constrained(self.objective(box, fingers, self.hull), box, self.hull, active)
                x, value = self.descend(hull, start, box, target)
                if value > accept:
                    self.note_block(self.full(box, x), active)
                    break
                block = None
                if not self.all_touch(self.full(box, x), fingers):
                    # Concave tips: their hulls touch, the exact shapes not yet. The exact descent stays near the
                    # hull pose, so a link blocking the way to where the hulls meet ends this round without it.
                    if (block := self.blocked_before_hulls_touch(self.full(box, x), fingers, links)) is None:
                        exact = self.constrained(self.objective(box, fingers, self.exact), box, self.exact, active)
                        x, _ = self.descend(exact, x, box, target)
                    else:
                        self.blocked = block
                contact = self.first_contact(self.full(box, x), fingers, pairs) if block is None else None
                if contact is not None:
                    return contact
                if self.blocked is None or self.blocked.pair in active or self.blocked.pair in held_apart:
                    break
                active = [*active, self.blocked.pair]
        return None

    def closest(self, pair: tuple[str, str]) -> tuple[np.ndarray, float]:
        """Closest approach of two tips within limits (exact distance of the best hull optimum), on a path from
        open free of self-collision (active-set constraints as in `tight`, then stopped where it blocks)."""
        box = self.box(pair)
        pairs = self.constraint_pairs(pair)
        best: tuple[np.ndarray, float] | None = None
        for start in self.starts(box):
            active: list[Pair] = []
            for _ in range(ACTIVE_SET_ROUNDS):
                objective = self.constrained(self.pair_objective(box, pair, self.hull), box, self.hull, active)
                x, _ = self.descend(objective, start, box, -math.inf)
                q = self.full(box, x)
                block = None
                if self.collision is not None and pairs:
                    q, block = self.collision.stop(self.open, q, pairs)
                if block is None or block.pair in active:
                    break
                active = [*active, block.pair]
            self.exact.set_configuration(q)
            d = self.exact.distance(*pair).distance
            if best is None or d < best[1] - 1e-12:
                best = (q, d)
        assert best is not None
        return best

    def touches_when_lifted(self, pair: tuple[str, str]) -> bool:
        box = self.box(pair, lifted=True)
        objective = self.pair_objective(box, pair, self.hull)
        lattice = [box.lower + (box.upper - box.lower) * f for f in (0.25, 0.75)]
        for start in self.starts(box, lattice):
            _, value = self.descend(objective, start, box, -PENETRATION_TARGET, clamp=False)
            if value <= 0:
                return True
        return False
