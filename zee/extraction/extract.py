"""Extraction of every primitive grasping action of a hand (DESIGN §3) into an ActionCatalog.

Two rule sets. "kinematic" (the default): a finger's Trig closes its flexion joints and leaves ab/adduction
open, FingFlex/TipFlex are its flexion joints nearest the palm/tip (roles.py), and every action's pose and
path from open is free of self-collision (selfcollision.py): a finger moving alone stops where it would
enter the palm or another finger; the pinch searches keep the other pairs apart as constraints. "reference":
the reference framework's literal rules (every own joint, chain order, tips only).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np

from schemas import (
    ActionCatalog,
    AnyAction,
    ApertureTable,
    Contact,
    FingFlex,
    MultiPinchTight,
    Note,
    PinchLoose,
    PinchTight,
    Rejection,
    SingleJointMultipleTips,
    TipFlex,
    Trig,
)
from zee.errors import HandDescriptionError
from zee.extraction.geometry import DEFAULT_CONTACT_TOLERANCE, Witness
from zee.extraction.pinch import PinchSearch
from zee.extraction.workers import Job, Workers
from zee.model.hand import HandModel
from zee.model.roles import FLEXION, JointRole, joint_roles

Progress = Callable[[str, int, int], None]
KINEMATIC, REFERENCE = "kinematic", "reference"
MIN_TRAVEL = 0.01  # an action stopped by self-collision before 1 % of its way does not exist


@dataclass
class Extraction:
    catalog: ActionCatalog
    queries: int  # distance queries made by the pinch search
    worker_cpu_s: float = 0.0  # CPU seconds spent in worker processes (this process's own are not counted)


class NoActions(HandDescriptionError):
    """Extraction found nothing: never a silent empty catalog."""

    code = "no_actions"


def require_actions(hand: HandModel, catalog: ActionCatalog) -> ActionCatalog:
    """`catalog`, or NoActions saying which fingers were examined and why nothing came out."""
    if catalog.actions:
        return catalog
    reasons = "; ".join(f"{r.kind} {' '.join(r.elements)}: {r.reason}" for r in catalog.rejected) or "no candidate"
    fingers = ", ".join(f.name for f in hand.fingers)
    raise NoActions(f"no actions: fingers {fingers} ({hand.choice.reason}); rejected: {reasons}",
                    hand.srdf_path or hand.urdf_path)


def extract(
    hand: HandModel, hand_id: str | None = None, progress: Progress | None = None,
    tolerance: float = DEFAULT_CONTACT_TOLERANCE, reference_rules: bool = False, workers: int = 1,
) -> Extraction:
    """Every primitive action of `hand`. `tolerance` (m): shapes closer than this touch, and no two links may
    overlap by more; `reference_rules`: the reference framework's literal rules (see the module docstring);
    `workers`: processes the pinch searches are spread over, forked from this one (workers.py says when that
    is safe); the catalog is the same for any number."""
    if not (0.0 < tolerance < 0.01):
        raise ValueError(f"contact tolerance {tolerance} m is not in (0, 0.01)")
    actions: list[AnyAction] = []
    rejected: list[Rejection] = []
    notes: list[Note] = []
    search = PinchSearch(hand, tolerance, self_collision=not reference_rules, lift_prismatic=not reference_rules)
    roles = {} if reference_rules else joint_roles(hand)
    notes += [Note("joint_role", [j], f"{r.finger}: {r.describe()}") for j, r in roles.items()]
    if search.collision is not None:
        notes += [Note("touching", list(search.collision.links_of(p)), f"overlap {1000 * d:.2f} mm at the open pose: "
                       "touching by design, not checked")
                  for p, d in search.collision.open_depth.items() if p in set(search.collision.touching_by_design)]
    with Workers(search, workers) as pool:
        actions += _stopped(pool, _finger_primitives(hand, rejected, roles if not reference_rules else None)
                            + _single_joint_multiple_tips(hand), rejected, notes)
        actions += _pinches(hand, pool, rejected, progress)
    catalog = ActionCatalog(
        hand=hand_id or hand.name,
        urdf_sha256=hand.urdf_sha256,
        srdf_sha256=hand.srdf_sha256,
        actions=actions,
        rejected=rejected,
        rules=REFERENCE if reference_rules else KINEMATIC,
        contact_tolerance=tolerance,
        joint_roles={j: r.role for j, r in roles.items()},
        notes=notes,
    )
    return Extraction(catalog, search.queries + pool.queries, pool.cpu_s)


def _targets(hand: HandModel, q: np.ndarray, joints: list[str]) -> dict[str, float]:
    return {name: float(q[hand.index(name)]) for name in joints}


def _stop(search: PinchSearch, indexed: tuple[int, AnyAction]) -> tuple[AnyAction | None, Rejection | Note | None]:
    """A single-finger or single-joint action shortened to where its path from open first blocks (with a note
    saying so), or rejected when that is before MIN_TRAVEL of its way."""
    hand, collision, (_, action) = search.hand, search.collision, indexed
    assert collision is not None
    kind = str(type(action).__struct_config__.tag)
    pose = hand.open_q.copy()
    for joint, value in action.targets.items():
        pose[hand.index(joint)] = value
    stopped, block = collision.stop(hand.open_q, pose, collision.relevant(action.targets))
    if block is None:
        return action, None
    travel = max((abs(stopped[i] - hand.open_q[i]) / abs(pose[i] - hand.open_q[i])
                  for i in (hand.index(j) for j in action.targets) if pose[i] != hand.open_q[i]), default=0.0)
    if travel < MIN_TRAVEL:
        return None, Rejection(kind, action.elements, f"cannot move: {block.describe()}")
    action.targets = _targets(hand, stopped, list(action.targets))
    return action, Note("stopped", [kind, *action.elements], f"stops at {100 * travel:.0f} % of its range: "
                                                               f"{block.describe()}")


def _stopped(workers: Workers, actions: list[AnyAction], rejected: list[Rejection],
             notes: list[Note]) -> list[AnyAction]:
    """`_stop` of each action (none without self-collision checks: the reference rules), in their order."""
    if workers.search.collision is None:
        return actions
    ended: dict[int, tuple[AnyAction | None, Rejection | Note | None]] = {}

    def follow(job: Job, result: tuple[AnyAction | None, Rejection | Note | None]) -> list[Job]:
        ended[job[1][0]] = result
        return []

    workers.run([(_stop, (k, a)) for k, a in enumerate(actions)], follow, lambda job: job[1][0])
    kept = []
    for k in range(len(actions)):
        action, said = ended[k]
        if isinstance(said, Rejection):
            rejected.append(said)
        elif said is not None:
            notes.append(said)
        if action is not None:
            kept.append(action)
    return kept


def _finger_primitives(
    hand: HandModel, rejected: list[Rejection], roles: dict[str, JointRole] | None
) -> list[AnyAction]:
    """Trig, TipFlex and FingFlex from the joints that move only one finger (only its flexion joints unless
    `roles` is None: the reference rules)."""
    actions: list[AnyAction] = []
    flexes: list[AnyAction] = []
    for finger in hand.fingers:
        own = [a for a in hand.actuated if hand.joint_tips[a] == (finger.name,)]
        elements = [finger.name]
        if not own:
            reason = "no actuated joint moves only this finger"
            rejected += [Rejection(kind, elements, reason) for kind in ("trig", "tip_flex", "fing_flex")]
            continue
        if roles is not None:
            flexion = [a for a in own if getattr(roles.get(a), "role", FLEXION) == FLEXION]
            if not flexion:
                reason = f"the joints moving only this finger ({', '.join(own)}) are all ab/adduction"
                rejected += [Rejection(kind, elements, reason) for kind in ("trig", "tip_flex", "fing_flex")]
                continue
            own = flexion
        actions.append(Trig("trig", elements, {a: hand.joint[a].closed for a in own}))
        if len(own) < 2:
            which = "flexion joint" if roles is not None else "actuated joint"
            reason = f"only one {which} ({own[0]}) moves only this finger"
            rejected += [Rejection(kind, elements, reason) for kind in ("tip_flex", "fing_flex")]
            continue
        by_depth = sorted(own, key=lambda a: (hand.chain_depth(a, finger.name), a))
        tip, palm = by_depth[-1], by_depth[0]
        flexes.append(TipFlex("tip_flex", elements, {tip: hand.joint[tip].closed}))
        flexes.append(FingFlex("fing_flex", elements, {palm: hand.joint[palm].closed}))
    return actions + sorted(flexes, key=lambda a: (a.name, a.elements))


def _single_joint_multiple_tips(hand: HandModel) -> list[AnyAction]:
    return [
        SingleJointMultipleTips(
            f"single_joint_multiple_tips_{len(tips)}", [a], {a: hand.joint[a].closed}, sorted(tips)
        )
        for a, tips in hand.joint_tips.items()
        if len(tips) >= 2
    ]


def _contact(pair: tuple[str, str], witness: Witness) -> Contact:
    point = 0.5 * (witness.point1 + witness.point2)
    return Contact(list(pair), [float(v) for v in point], [float(v) for v in witness.normal], witness.distance)


@dataclass
class _PairOutcome:
    """What the search of one pair of tips found: a pinch (tight, else loose, or none) and the rejections."""

    tight: PinchTight | None
    loose: PinchLoose | None
    rejected: list[Rejection]
    target: np.ndarray | None  # the tight pinch's pose: where multi-pinch searches start


def _search_pair(search: PinchSearch, pair: tuple[str, str]) -> _PairOutcome:
    hand, elements = search.hand, list(pair)
    rejected: list[Rejection] = []
    joints = hand.tips_of(pair)
    open_distance = search.exact_distances(search.open, pair)[pair].distance
    if open_distance <= search.tolerance:  # a pinch would close nothing (PAL Hey5's actuator spheres in its palm)
        why = f"the tips touch at the open pose already (gap {1000 * open_distance:.2f} mm)"
        return _PairOutcome(None, None, [Rejection("pinch_tight", elements, why)], None)
    target = search.tight(pair)
    if target is not None:
        witness = search.exact_distances(target, pair)[pair]
        closures, apertures = search.aperture_table(target, pair)
        tight = PinchTight("pinch_tight", elements, _targets(hand, target, joints), _contact(pair, witness),
                           open_distance, ApertureTable(closures, apertures))
        return _PairOutcome(tight, None, rejected, target)
    blocked, loose = search.blocked, None
    closest, distance = search.closest(pair)
    if distance >= open_distance - 1e-9:
        rejected.append(Rejection("pinch_loose", elements, "the tips never come closer than at the open pose"))
    elif not search.touches_when_lifted(pair):
        rejected.append(Rejection(
            "pinch_loose", elements,
            f"the tips cannot touch even with the joint limits lifted (closest {distance:.4f} m within limits)",
        ))
    else:
        witness = search.exact_distances(closest, pair)[pair]
        closures, apertures = search.aperture_table(closest, pair)
        loose = PinchLoose("pinch_loose", elements, _targets(hand, closest, joints), _contact(pair, witness),
                           open_distance, ApertureTable(closures, apertures))
    why = (f"the tips touch only where {blocked.describe()}" if blocked is not None
           else f"the tips cannot touch within the joint limits (closest {distance:.4f} m)")
    rejected.append(Rejection("pinch_tight", elements, why))
    return _PairOutcome(None, loose, rejected, None)


def _search_set(search: PinchSearch, job: tuple[tuple[str, ...], list[np.ndarray]]) -> MultiPinchTight | Rejection:
    """A multi-pinch of the fingers from the starts given, or why there is none."""
    fingers, starts = job
    target = search.tight(fingers, starts)
    if target is None:
        why = "no pose found with every tip touching another of the set"
        if search.blocked is not None:
            why += f" (closest tried: {search.blocked.describe()})"
        return Rejection("multi_pinch_tight", list(fingers), why)
    distances = search.exact_distances(target, fingers)
    contacts = [_contact(p, w) for p, w in distances.items() if search.exact.touching(*p)]
    return MultiPinchTight(f"multi_pinch_tight_{len(fingers)}", list(fingers),
                           _targets(search.hand, target, search.hand.tips_of(fingers)), contacts)


def _set_label(fingers: tuple[str, ...]) -> str:
    return f"multi_pinch_tight_{len(fingers)} {'–'.join(fingers)}"


def _pinches(
    hand: HandModel, workers: Workers, rejected: list[Rejection], progress: Progress | None
) -> list[AnyAction]:
    """Every pair's pinch, then every set's multi-pinch, searched as soon as the pairs it starts from are."""
    search = workers.search
    names = [f.name for f in hand.fingers if f.geometries and hand.tips_of([f.name])]
    for f in hand.fingers:
        if f.name not in names:
            why = "fingertip has no collision geometry" if not f.geometries else "no actuated joint moves it"
            rejected.append(Rejection("pinch_tight", [f.name], why))
    pairs = list(combinations(names, 2))
    sets = [s for n in range(3, len(names) + 1) for s in combinations(names, n)]
    outcomes: dict[tuple[str, str], _PairOutcome] = {}
    found: dict[tuple[str, ...], MultiPinchTight | Rejection] = {}
    unsearched = {fingers: set(combinations(fingers, 2)) for fingers in sets}  # pairs not searched yet

    def step(what: str) -> None:
        if progress:
            progress(what, len(outcomes) + len(found), len(pairs) + len(sets))

    def set_job(fingers: tuple[str, ...]) -> list[Job]:
        """The set's search, from its pairs' pinch poses, or none when a tip has no partner there."""
        inside = {p: t for p in pairs if set(p) <= set(fingers) and (t := outcomes[p].target) is not None}
        alone = [f for f in fingers if not any(f in p for p in inside)]
        if not alone:
            return [(_search_set, (fingers, [search.merged(inside), *inside.values()]))]
        found[fingers] = Rejection("multi_pinch_tight", list(fingers), f"{', '.join(alone)} cannot touch any other tip")
        step(_set_label(fingers))
        return []

    def follow(job: Job, result: Any) -> list[Job]:  # a _PairOutcome, or a set's MultiPinchTight | Rejection
        if job[0] is _search_set:
            fingers = job[1][0]
            found[fingers] = result
            step(_set_label(fingers))
            return []
        pair = job[1]
        outcomes[pair] = result
        step(f"pinch {pair[0]}–{pair[1]}")
        ready = []
        for fingers, left in unsearched.items():
            if pair in left:
                left.discard(pair)
                if not left:
                    ready += set_job(fingers)
        return ready

    position = {elements: k for k, elements in enumerate([*pairs, *sets])}

    def order(job: Job) -> tuple[int, int, int]:
        """Pairs first (sets wait for them), then the larger sets: the longest searches."""
        if job[0] is _search_set:
            return 1, -len(job[1][0]), position[job[1][0]]
        return 0, 0, position[job[1]]

    workers.run([(_search_pair, pair) for pair in pairs], follow, order)
    for pair in pairs:
        rejected += outcomes[pair].rejected
    rejected += [r for fingers in sets if isinstance(r := found[fingers], Rejection)]
    tight: list[AnyAction] = [o.tight for p in pairs if (o := outcomes[p]).tight is not None]
    loose: list[AnyAction] = [o.loose for p in pairs if (o := outcomes[p]).loose is not None]
    return tight + loose + [m for fingers in sets if isinstance(m := found[fingers], MultiPinchTight)]
