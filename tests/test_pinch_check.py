"""Every pinch of every hand, checked independently of the search code.

The tip geometries come from a fresh Pinocchio load of the URDF (not from the extractor's shapes or hulls),
posed at the stored targets, and measured with Pinocchio's own distance computation.
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import combinations
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import ALL_HANDS, extraction, hand_files, load_hand, tiered
from handtext import SRDF, URDF, write_hand

from schemas import MultiPinchTight, PinchLoose, PinchTight
from zee.extraction.extract import extract
from zee.model.hand import HandModel


def tip_distance_fn(name: str) -> Callable[[dict[str, float], str, str], float]:
    urdf, _ = hand_files(name)
    hand = load_hand(name)
    model, geom = pin.buildModelsFromUrdf(str(urdf), package_dirs=[str(urdf.parent)],
                                          geometry_types=[pin.GeometryType.COLLISION])
    data, geom_data = model.createData(), None
    tip_geoms = {
        f.name: [i for i, g in enumerate(geom.geometryObjects) if model.frames[g.parentFrame].name == f.fingertip]
        for f in hand.fingers
    }
    for a, b in combinations(sorted(tip_geoms), 2):
        for i in tip_geoms[a]:
            for j in tip_geoms[b]:
                geom.addCollisionPair(pin.CollisionPair(i, j))
    geom_data = pin.GeometryData(geom)

    def distance(targets: dict[str, float], finger1: str, finger2: str) -> float:
        q_act = hand.open_q.copy()
        for joint, value in targets.items():
            q_act[hand.index(joint)] = value
        q = hand.pin_configuration(hand.full_positions(q_act))
        pin.updateGeometryPlacements(model, data, geom, geom_data, q)
        best = np.inf
        wanted = {frozenset((i, j)) for i in tip_geoms[finger1] for j in tip_geoms[finger2]}
        for k, pair in enumerate(geom.collisionPairs):
            if frozenset((pair.first, pair.second)) in wanted:
                best = min(best, pin.computeDistance(geom, geom_data, k).min_distance)
        return best

    return distance


@pytest.mark.parametrize("name", tiered(ALL_HANDS))
def test_every_pinch_touches_or_approaches(name: str) -> None:
    actions = extraction(name).catalog.actions
    distance = tip_distance_fn(name)
    for action in actions:
        if isinstance(action, PinchTight):
            d = distance(action.targets, *action.elements)
            assert abs(d) <= 1e-3, f"{name} {action.elements}: tight pinch tips {d} m apart"
            assert distance({}, *action.elements) == pytest.approx(action.open_distance, abs=1e-6)
        elif isinstance(action, PinchLoose):
            d = distance(action.targets, *action.elements)
            assert 0 < d < distance({}, *action.elements), f"{name} {action.elements}: loose pinch at {d} m"
        elif isinstance(action, MultiPinchTight):
            for finger in action.elements:
                nearest = min(distance(action.targets, finger, other) for other in action.elements if other != finger)
                assert nearest <= 1e-3, f"{name} {action.elements}: {finger} touches no other tip ({nearest} m)"
        if isinstance(action, PinchTight | PinchLoose):
            table = action.aperture
            assert table.closure[0] == 0 and table.closure[-1] == 100
            assert all(a >= b for a, b in zip(table.aperture, table.aperture[1:], strict=False))
            assert table.aperture[0] == pytest.approx(max(action.open_distance, 0), abs=1e-6)


@pytest.mark.parametrize("name", tiered(ALL_HANDS))
def test_only_joints_moving_the_involved_tips_are_set(name: str) -> None:
    hand = load_hand(name)
    for action in extraction(name).catalog.actions:
        fingers = getattr(action, "fingers", None) or action.elements
        movers = set(hand.tips_of(fingers))
        assert set(action.targets) <= movers, f"{action.name} {action.elements} sets joints outside {movers}"
        for joint, value in action.targets.items():
            assert hand.joint[joint].lower <= value <= hand.joint[joint].upper


@pytest.mark.parametrize("name", tiered(ALL_HANDS))
def test_pinch_kinds_are_exclusive(name: str) -> None:
    actions = extraction(name).catalog.actions
    tight = {tuple(a.elements) for a in actions if isinstance(a, PinchTight)}
    loose = {tuple(a.elements) for a in actions if isinstance(a, PinchLoose)}
    assert not tight & loose, name


def test_jaws_that_stop_just_short_of_each_other_are_a_loose_pinch(tmp_path: Path) -> None:
    """Two prismatic jaws of their own (no mimic) whose limits leave the pads 2 mm apart, as Unitree's Dex1-1
    gripper leaves them 1.1 mm: with their travel lifted they would touch, so closing both is a loose pinch, at
    both limits. The reference framework lifts revolute limits only: under its rules there is no pinch."""
    urdf = URDF.replace('<limit lower="0" upper="0.02"', '<limit lower="0" upper="0.0165"')
    urdf = urdf.replace('<limit lower="-0.02" upper="0"', '<limit lower="-0.0165" upper="0"')
    urdf = urdf.replace('<mimic joint="left_joint" multiplier="-1" offset="0"/>', "")
    hand = HandModel(*write_hand(tmp_path, urdf))
    loose = [a for a in extract(hand).catalog.actions if isinstance(a, PinchLoose)]
    assert [(a.elements, a.targets) for a in loose] == [(["left_finger", "right_finger"], {"left_joint": 0.0165,
                                                                             "right_joint": -0.0165})]
    assert loose[0].closest.distance == pytest.approx(0.002, abs=1e-6)
    reference = extract(hand, reference_rules=True)
    assert not [a for a in reference.catalog.actions if isinstance(a, PinchLoose | PinchTight)]
    assert any(r.kind == "pinch_loose" and "lifted" in r.reason for r in reference.catalog.rejected)


def test_tips_touching_at_the_open_pose_make_no_pinch(tmp_path: Path) -> None:
    """A pinch closes tips that are apart: two whose shapes already overlap open (PAL Hey5's actuator spheres,
    inside its palm) would be a 'pinch' that moves nothing. Rejected, saying why."""
    urdf = URDF.replace('<origin xyz="-0.02 0 0.005"/>', '<origin xyz="-0.001 0 0.005"/>')
    urdf = urdf.replace('<origin xyz="0.02 0 0.005"/>', '<origin xyz="0.001 0 0.005"/>')
    srdf = SRDF.replace("</robot>", '  <group_state name="open" group="fingers"><joint name="left_joint" value="0"/>'
                                    "</group_state>\n</robot>")
    catalog = extract(HandModel(*write_hand(tmp_path, urdf, srdf))).catalog
    assert not [a for a in catalog.actions if isinstance(a, PinchTight | PinchLoose)]
    (why,) = [r.reason for r in catalog.rejected if r.kind == "pinch_tight"]
    assert why.startswith("the tips touch at the open pose already (gap -3.00 mm)"), why
