"""Actions a real hand can do (#19): no self-collision, flexion before ab/adduction, the contact tolerance.

The self-collision check is independent of the search code: `selfcheck.Checker` reloads the description in
a fresh Pinocchio model with its own coal shapes, poses every action at 21 points of its path from open
(both ends included) and measures every checked link pair.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import msgspec
import numpy as np
import pytest
from conftest import ALL_HANDS, corpus_files, extraction, load_hand, tiered
from selfcheck import Checker
from wildhands import wild_extraction, wild_files, wild_model

from schemas import ActionCatalog, MultiPinchTight, PinchLoose, PinchTight
from schemas.catalog import DEFAULT_CONTACT_TOLERANCE
from zee.extraction.extract import extract
from zee.extraction.pinch import SCAN_STEPS, PinchSearch
from zee.extraction.selfcollision import Block, Pair
from zee.model.hand import HandModel

WILD_HANDS = ["allegro", "shadow", "robotiq_2f85", "panda"]


def _loaded(name: str) -> tuple[HandModel, ActionCatalog]:
    if name.startswith("wild:"):
        wild = name.removeprefix("wild:")
        return wild_model(wild), wild_extraction(wild).catalog
    return load_hand(name), extraction(name).catalog


@pytest.mark.timeout(900)  # the SVH's meshes: ~22 actions × 21 poses × 200 pairs, slow on a loaded machine
@pytest.mark.parametrize("name", tiered(ALL_HANDS + [f"wild:{n}" for n in WILD_HANDS]))
def test_no_action_passes_through_the_hand(name: str) -> None:
    hand, catalog = _loaded(name)
    tolerance = catalog.contact_tolerance
    assert tolerance == DEFAULT_CONTACT_TOLERANCE and catalog.rules == "kinematic"
    checker = Checker(hand)
    slack = 1e-5  # two loads of one description agree to far better; this only absorbs rounding
    for action in catalog.actions:
        allowed: set[frozenset[str]] = set()
        if isinstance(action, PinchTight | PinchLoose):  # the intended contact (a multi-pinch's tips are checked)
            a, b = (hand.finger[f].fingertip for f in action.elements)
            allowed = {frozenset((a, b))}
        overlaps = checker.overlaps(action.targets, tolerance + slack, allowed)
        assert not overlaps, f"{name} {action.name} {action.elements}: {overlaps[:3]}"


@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", tiered(ALL_HANDS + [f"wild:{n}" for n in WILD_HANDS]))
def test_multi_pinch_tips_touch(name: str) -> None:
    hand, catalog = _loaded(name)
    checker = Checker(hand)
    link_geoms = {f.name: [i for i, link in enumerate(checker.link) if link == f.fingertip] for f in hand.fingers}
    for action in catalog.actions:
        if not isinstance(action, MultiPinchTight):
            continue
        q = hand.open_q.copy()
        for joint, value in action.targets.items():
            q[hand.index(joint)] = value
        checker._pose(q)
        for finger in action.elements:
            nearest = min(
                checker.distance(i, j)
                for other in action.elements if other != finger
                for i in link_geoms[finger] for j in link_geoms[other]
            )
            assert nearest <= catalog.contact_tolerance + 1e-5, f"{name} {action.elements}: {finger} {nearest}"


@pytest.mark.slow
def test_allegro_flexes_its_knuckles() -> None:
    hand, catalog = wild_model("allegro"), wild_extraction("allegro").catalog
    index = next(f.name for f in hand.fingers if f.fingertip == "link_3.0_tip")
    actions = {(a.name, tuple(a.elements)): a for a in catalog.actions}
    assert list(actions[("fing_flex", (index,))].targets) == ["joint_1.0"]
    assert "joint_0.0" not in actions[("trig", (index,))].targets  # ab/adduction left at open
    assert catalog.joint_roles["joint_0.0"] == "abduction" and catalog.joint_roles["joint_1.0"] == "flexion"
    assert any(n.kind == "joint_role" and n.elements == ["joint_0.0"] for n in catalog.notes)


@pytest.mark.slow
def test_shadow_flexes_its_knuckles() -> None:
    catalog = wild_extraction("shadow").catalog
    actions = {(a.name, tuple(a.elements)): a for a in catalog.actions}
    assert list(actions[("fing_flex", ("rh_first_finger",))].targets) == ["rh_FFJ3"]
    assert "rh_FFJ4" not in actions[("trig", ("rh_first_finger",))].targets
    assert catalog.joint_roles["rh_FFJ4"] == "abduction"


def test_robotiq_2f85_pads_pinch_tightly_at_the_default_tolerance() -> None:
    hand = wild_model("robotiq_2f85")
    pinches = [a for a in wild_extraction("robotiq_2f85").catalog.actions if isinstance(a, PinchTight)]
    assert [sorted(a.elements) for a in pinches] == [sorted(f.name for f in hand.fingers)]
    assert 0 <= pinches[0].contact.distance <= DEFAULT_CONTACT_TOLERANCE
    # A tolerance below the pads' 0.16 mm closest gap makes it loose again: the option is what decides.
    tight = extract(hand, tolerance=1e-4).catalog
    assert not any(isinstance(a, PinchTight) for a in tight.actions)
    assert tight.contact_tolerance == 1e-4


def test_a_finger_stops_where_it_would_enter_the_palm() -> None:
    catalog = extraction("bundled:three_finger").catalog
    hand = load_hand("bundled:three_finger")
    trig = next(a for a in catalog.actions if a.name == "trig" and a.elements == ["finger_a"])
    literal = next(a for a in extraction("bundled:three_finger", reference=True).catalog.actions
                   if a.name == "trig" and a.elements == ["finger_a"])
    assert literal.targets == {j: hand.joint[j].closed for j in literal.targets}
    assert any(abs(trig.targets[j]) < abs(literal.targets[j]) for j in trig.targets)  # stopped short
    assert any(n.kind == "stopped" and n.elements == ["trig", "finger_a"] and "palm" in n.note
               for n in catalog.notes)


def test_the_check_finds_a_finger_in_the_palm() -> None:
    """The independent check can fail: the literal Trig that the extractor stops short goes into the palm."""
    hand = load_hand("bundled:three_finger")
    literal = next(a for a in extraction("bundled:three_finger", reference=True).catalog.actions
                   if a.name == "trig" and a.elements == ["finger_a"])
    overlaps = Checker(hand).overlaps(literal.targets, DEFAULT_CONTACT_TOLERANCE, set())
    assert overlaps and any("palm" in " ".join(o.links) for o in overlaps), overlaps
    assert all(o.depth > DEFAULT_CONTACT_TOLERANCE for o in overlaps)


class _Recording(PinchSearch):
    """A pinch search that keeps, for each contact it rules out, the pose tried and the block it named."""

    def __init__(self, hand: HandModel) -> None:
        super().__init__(hand)
        self.ruled_out: list[tuple[np.ndarray, Block]] = []

    def first_contact(self, pose: np.ndarray, fingers: tuple[str, ...],
                      pairs: Sequence[Pair] = ()) -> np.ndarray | None:
        before = self.blocked
        contact = super().first_contact(pose, fingers, pairs)
        if contact is None and self.blocked is not None and self.blocked is not before:
            self.ruled_out.append((pose, self.blocked))
        return contact


def test_a_block_before_the_tips_touch_rules_the_contact_out() -> None:
    """A contact is ruled out where the way to it is blocked before the tips touch, and the block is real: the
    independent check finds the named links deeper than half the tolerance at the named point of the way."""
    hand = load_hand("bundled:three_finger")
    search = _Recording(hand)
    assert search.tight(("finger_b", "finger_c")) is None
    assert search.ruled_out
    check = Checker(hand)
    for pose, block in search.ruled_out:
        assert block.closure is not None
        at = hand.open_q + block.closure * (pose - hand.open_q)
        pair = next(p for p in check.pairs if {check.link[p[0]], check.link[p[1]]} == set(block.links))
        assert check.depths(at, [pair], search.tolerance / 2)[pair] > search.tolerance / 2, block
        # the tips do touch further on: it is the way there that rules the contact out
        further = hand.open_q + min(1.0, block.closure + 1 / SCAN_STEPS) * (pose - hand.open_q)
        assert search.all_touch(further, ("finger_b", "finger_c"))


def test_reference_rules_are_recorded_and_deterministic() -> None:
    first = extract(load_hand("test_ee_spread"), reference_rules=True).catalog
    again = extract(HandModel(*corpus_files("test_ee_spread")), reference_rules=True).catalog
    assert msgspec.json.encode(first) == msgspec.json.encode(again)
    assert first.rules == "reference" and first.joint_roles == {}


@pytest.mark.process
def test_cli_contact_tolerance_and_explain(tmp_path: Path) -> None:
    urdf, srdf = wild_files("robotiq_2f85")
    run = subprocess.run(
        [sys.executable, "-m", "zee.cli", "extract", str(urdf), "--contact-tolerance", "0.0001", "--json", "-q"],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0, run.stderr
    catalog = msgspec.json.decode(run.stdout, type=ActionCatalog)
    assert catalog.contact_tolerance == 0.0001
    bad = subprocess.run([sys.executable, "-m", "zee.cli", "extract", "two_finger", "--contact-tolerance", "-1"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--contact-tolerance" in bad.stderr
    urdf, srdf = corpus_files("test_ee_spread")
    explained = subprocess.run([sys.executable, "-m", "zee.cli", "extract", str(urdf), str(srdf), "--explain"],
                               capture_output=True, text=True, timeout=120)
    assert explained.returncode == 0 and "abduction" in explained.stdout and "joint_role" in explained.stdout


@pytest.mark.parametrize("name", tiered(ALL_HANDS))
def test_mimic_followers_stay_inside_their_own_limits(name: str) -> None:
    hand = load_hand(name)
    for q in (hand.lower, hand.upper, hand.open_q, hand.closed_q):
        for joint, value in zip(hand.joints, hand.full_positions(q), strict=True):
            assert joint.lower - 1e-12 <= value <= joint.upper + 1e-12, f"{name} {joint.name} {value}"


SYMMETRIC_JAWS = """<?xml version="1.0"?>
<robot name="jaws">
  <link name="palm"><collision><geometry><box size="0.06 0.02 0.01"/></geometry></collision></link>
""" + "".join(f"""  <link name="{side}"><collision><origin xyz="0 0 0.025"/>
    <geometry><box size="0.005 0.01 0.04"/></geometry></collision></link>
  <joint name="{side}_joint" type="revolute">
    <parent link="palm"/><child link="{side}"/><origin xyz="{x} 0 0.005"/><axis xyz="0 1 0"/>
    <limit lower="-0.6" upper="0.6" effort="1" velocity="1"/>
  </joint>
""" for side, x in (("left", -0.025), ("right", 0.025))) + "</robot>\n"


def test_a_joint_with_limits_symmetric_about_open_closes_towards_the_other_tips(tmp_path: Path) -> None:
    """The MIA hand's index flexes over ±1.4 rad from 0: the closed bound (the limit farther from open) is a tie,
    which went to the lower limit and bent the index backwards. A flexion joint's tie goes to the limit that brings
    the fingertip nearer the other fingertips: here each jaw towards the other."""
    (tmp_path / "jaws.urdf").write_text(SYMMETRIC_JAWS)
    hand = HandModel(tmp_path / "jaws.urdf")
    trig = {a.elements[0]: a.targets for a in extract(hand).catalog.actions if a.name == "trig"}
    assert trig == {"left": {"left_joint": 0.6}, "right": {"right_joint": -0.6}}
    # The model's closed bound says the same, so the commander's closing direction (stall semantics) agrees.
    assert (hand.joint["left_joint"].closed, hand.joint["right_joint"].closed) == (0.6, -0.6)


PINNED_JAWS = """<?xml version="1.0"?>
<robot name="pinned">
  <link name="palm"><collision><geometry><box size="0.08 0.02 0.01"/></geometry></collision></link>
""" + "".join(f"""  <link name="{side}"><collision><origin xyz="0 0 0.03"/>
    <geometry><box size="0.01 0.01 0.06"/></geometry></collision></link>
  <link name="{side}_pad"><collision><origin xyz="0 0 0.065"/>
    <geometry><box size="0.01 0.01 0.01"/></geometry></collision></link>
  <link name="{side}_knuckle"><collision><origin xyz="0 0 0.02"/>
    <geometry><box size="0.01 0.01 0.04"/></geometry></collision></link>
  <joint name="{side}_joint" type="revolute">
    <parent link="palm"/><child link="{side}"/><origin xyz="{x} 0 0.005"/><axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <joint name="{side}_pad_joint" type="fixed"><parent link="{side}"/><child link="{side}_pad"/></joint>
  <joint name="{side}_knuckle_joint" type="revolute">
    <parent link="palm"/><child link="{side}_knuckle"/><origin xyz="{x + dx} 0 0.005"/><axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/><mimic joint="{side}_joint"/>
  </joint>
""" for side, x, dx in (("left", -0.03, 0.008), ("right", 0.03, -0.008))) + "</robot>\n"


def test_links_fixed_to_a_pair_pinned_by_design_are_pinned_too(tmp_path: Path) -> None:
    """A linkage the URDF cut open: each jaw's knuckle overlaps it at the open pose (touching by design, a
    Robotiq 2F-85's inner finger in its inner knuckle), and the pad fixed to the jaw goes with it: pad and
    knuckle are not checked either (the ROS-Industrial 2F-85 stopped at 7 % with its pad "entering" the knuckle).
    The pads still may not enter each other or the palm."""
    (tmp_path / "pinned.urdf").write_text(PINNED_JAWS)
    hand = HandModel(tmp_path / "pinned.urdf")
    search = PinchSearch(hand)
    assert search.collision is not None
    links = {frozenset(search.collision.links_of(p)) for p in search.collision.pairs}
    pinned = {frozenset(search.collision.links_of(p)) for p in search.collision.touching_by_design}
    assert pinned == {frozenset(("left", "left_knuckle")), frozenset(("right", "right_knuckle"))}
    assert not links & {frozenset(("left_pad", "left_knuckle")), frozenset(("right_pad", "right_knuckle"))}
    assert {frozenset(("left_pad", "right_pad")), frozenset(("left_pad", "right_knuckle"))} <= links
