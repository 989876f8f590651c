"""Clearance certificates (zee/extraction/clearance.py) never claim more room than there is.

Distances are measured here with a fresh Pinocchio placement and coal's own distance on the exact shapes
(mesh–mesh for meshes), not with the search code; poses are random within the limits, near and far from the
recorded ones, so some certificates still hold (positive bound) and some have run out.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
from conftest import load_hand

from zee.extraction.clearance import Clearance
from zee.model.hand import HandModel

# Primitives on revolute joints, prismatic jaws, a linear mimic, meshes.
HANDS = ["bundled:five_finger", "bundled:parallel_gripper", "two_finger_mimic", "robotiq_2f_140"]


def measured(hand: HandModel, q_act: np.ndarray) -> tuple[np.ndarray, dict[tuple[int, int], float]]:
    """Joint values and the exact distance of every collision pair at `q_act`."""
    full = hand.full_positions(q_act)
    data, geom_data = hand.model.createData(), pin.GeometryData(hand.geom)
    pin.updateGeometryPlacements(hand.model, data, hand.geom, geom_data, hand.pin_configuration(full))
    request = coal.DistanceRequest()
    request.enable_signed_distance = True
    objects = hand.geom.geometryObjects

    def distance(a: int, b: int) -> float:
        ta, tb = (coal.Transform3s(geom_data.oMg[i].rotation, geom_data.oMg[i].translation) for i in (a, b))
        result = coal.DistanceResult()
        coal.distance(objects[a].geometry, ta, objects[b].geometry, tb, request, result)
        return float(result.min_distance)

    return full, {p: distance(*p) for p in hand.collision_pairs}


@pytest.mark.parametrize("name", HANDS)
def test_a_certificate_bounds_the_distance_from_below(name: str) -> None:
    hand = load_hand(name)
    rng = np.random.default_rng(7)
    clearance = Clearance(hand)
    pairs = list(hand.collision_pairs)
    span = hand.upper - hand.lower
    holding = 0
    for _ in range(10):
        q0 = rng.uniform(hand.lower, hand.upper)
        full0, d0 = measured(hand, q0)
        for p in pairs:
            clearance.record(p, full0, d0[p])
        for scale in (0.01, 0.05, 0.3):
            q1 = np.clip(q0 + scale * span * rng.uniform(-1, 1, len(q0)), hand.lower, hand.upper)
            full1, d1 = measured(hand, q1)
            for p, bound in zip(pairs, clearance.bounds(pairs, full1), strict=True):
                assert bound <= d1[p] + 1e-9, f"{name} {p}: certified {bound:.6f} m, measured {d1[p]:.6f} m"
                holding += bound > 0
    assert holding > 0, "no certificate held anywhere: the test exercised nothing"


def test_no_certificate_outside_the_limits_or_without_room() -> None:
    hand = load_hand("bundled:five_finger")
    clearance = Clearance(hand)
    pair = hand.collision_pairs[0]
    full = hand.full_positions(hand.open_q)
    clearance.record(pair, None, 0.01)  # a pose outside the limits: not kept
    clearance.record(pair, full, -0.001)  # overlapping: nothing to certify
    assert clearance.bounds([pair], full)[0] == -np.inf
    clearance.record(pair, full, 0.01)
    assert clearance.apart(pair, full) and not clearance.apart(pair, full, threshold=0.02)
    assert clearance.bounds([pair], None)[0] == -np.inf


def extremes(hand: HandModel, full: np.ndarray, index: int) -> np.ndarray:
    """World positions of the centre of geometry `index`'s bounding sphere and of the sphere's six points on
    its local axes, at joint values `full` (a fresh Pinocchio placement): points fixed to the shape, as far
    from its centre as any of it."""
    data, geom_data = hand.model.createData(), pin.GeometryData(hand.geom)
    pin.updateGeometryPlacements(hand.model, data, hand.geom, geom_data, hand.pin_configuration(full))
    shape = hand.geom.geometryObjects[index].geometry
    shape.computeLocalAABB()
    local = shape.aabb_center + np.vstack([np.zeros(3), shape.aabb_radius * np.eye(3), -shape.aabb_radius * np.eye(3)])
    placement = geom_data.oMg[index]
    return local @ placement.rotation.T + placement.translation


@pytest.mark.parametrize("name", HANDS)
def test_motion_bounds_how_far_a_shape_moves(name: str) -> None:
    hand = load_hand(name)
    rng = np.random.default_rng(11)
    clearance = Clearance(hand)
    span = hand.upper - hand.lower
    tight = 0.0
    for _ in range(10):
        q0 = rng.uniform(hand.lower, hand.upper)
        for scale in (0.001, 0.05, 0.5):
            q1 = np.clip(q0 + scale * span * rng.uniform(-1, 1, len(q0)), hand.lower, hand.upper)
            before, after = hand.full_positions(q0), hand.full_positions(q1)
            for g in range(len(hand.geom.geometryObjects)):
                moved = float(np.linalg.norm(extremes(hand, after, g) - extremes(hand, before, g), axis=1).max())
                bound = clearance.motion([g], before, after)
                assert moved <= bound + 1e-12, f"{name} geometry {g}: moved {moved:.3e} m, bound {bound:.3e} m"
                tight = max(tight, moved / bound if bound > 0 else 0.0)
    assert tight > 0.1, f"the bound is never within 10x of the motion ({tight:.3f}): it says too little"
    assert clearance.motion([], hand.full_positions(hand.lower), hand.full_positions(hand.upper)) == 0.0



@pytest.mark.parametrize("name", ["bundled:five_finger", "two_finger_mimic", "heri_II"])
def test_swept_bounds_how_much_closer_a_pair_comes_along_a_path(name: str) -> None:
    """Anywhere on the straight path from one pose to another, a pair is no closer than its distance at the
    start less what `swept` says (heri_II: non-linear followers, which may move back and forth)."""
    hand = load_hand(name)
    rng = np.random.default_rng(5)
    clearance = Clearance(hand)
    pairs = list(hand.collision_pairs)
    tight = 0.0
    for _ in range(2):
        start, pose = rng.uniform(hand.lower, hand.upper), rng.uniform(hand.lower, hand.upper)
        before, d0 = measured(hand, start)
        bounds = clearance.swept(pairs, before, hand.full_positions(pose))
        for c in np.linspace(0.0, 1.0, 6):
            _, d = measured(hand, start + c * (pose - start))
            for p, bound in zip(pairs, bounds, strict=True):
                if d0[p] > 0:
                    assert d[p] >= d0[p] - bound - 1e-9, f"{name} {p} at {c:.1f}: {d0[p]:.6f} m → {d[p]:.6f} m, " \
                                                         f"swept bound {bound:.6f} m"
                    tight = max(tight, (d0[p] - d[p]) / bound if bound > 0 else 0.0)
    assert tight > 0.1, f"the bound is never within 10x of the approach ({tight:.3f}): it says too little"
