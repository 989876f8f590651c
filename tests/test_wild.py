"""Real hand descriptions used as they are (issue #12): packages, xacro, end effectors, inference, boundary."""

from __future__ import annotations

from pathlib import Path

import handtext
import msgspec
import pytest
from conftest import tiered
from wildhands import wild_extraction, wild_files, wild_model, wild_path

from schemas import PinchLoose, PinchTight, SingleJointMultipleTips, Trig
from zee import cli
from zee.errors import HandDescriptionError
from zee.extraction.extract import extract
from zee.model.hand import HandModel
from zee.model.kintree import SeveralHands
from zee.model.srdf import UnknownEndEffector

PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]


def targets_of(name: str) -> set[str]:
    return {joint for action in wild_extraction(name).catalog.actions for joint in action.targets}


def kinds(name: str, kind: type) -> list:
    return [a for a in wild_extraction(name).catalog.actions if isinstance(a, kind)]


# ------------------------------------------------------------------------------------------------ panda


@pytest.mark.parametrize("name", ["panda", "panda_no_srdf"])
def test_panda_is_its_two_fingers_and_never_its_arm(name: str) -> None:
    hand = wild_model(name)
    assert [f.name for f in hand.fingers] == ["panda_leftfinger", "panda_rightfinger"]
    assert hand.palm == "panda_hand"
    single = kinds(name, SingleJointMultipleTips)
    assert [(a.name, a.elements) for a in single] == [("single_joint_multiple_tips_2", ["panda_finger_joint1"])]
    pinches = kinds(name, PinchTight)
    assert [a.elements for a in pinches] == [["panda_leftfinger", "panda_rightfinger"]]
    assert not targets_of(name) & set(PANDA_ARM)
    # The arm is outside the hand: never actuated, so neither the commander nor a HAL ever moves it.
    assert hand.outside == PANDA_ARM
    assert not set(hand.actuated) & set(PANDA_ARM)
    assert hand.hand_joints == ["panda_finger_joint1", "panda_finger_joint2"]
    info = hand.info()
    assert {j.name for j in info.joints if j.kind == "outside"} == set(PANDA_ARM)
    assert not set(info.actuated) & set(PANDA_ARM)


@pytest.mark.parametrize("name", ["panda", "panda_no_srdf"])
def test_panda_opens_with_its_fingers_apart_and_closes_them(name: str) -> None:
    """Zero, the default open value, is the Panda's fingers touching: without the SRDF's open state the finger
    joint opens at its other limit, so closing brings the fingers together, as with the SRDF."""
    hand = wild_model(name)
    finger = hand.joint["panda_finger_joint1"]
    assert (finger.open, finger.closed) == ((0.035, 0.0) if name == "panda" else (0.04, 0.0))
    assert hand.joint["panda_finger_joint2"].open == finger.open  # its mimic follows
    assert set(hand.opened_apart) == (set() if name == "panda" else {"panda_finger_joint1"})
    (pinch,) = kinds(name, PinchTight)
    assert pinch.open_distance > 0.06  # apart at open, by about twice the opening
    assert 0.0 <= pinch.targets["panda_finger_joint1"] < 0.001  # the fingers meet near their closed limit
    (single,) = kinds(name, SingleJointMultipleTips)
    assert single.targets == {"panda_finger_joint1": 0.0}


# The tests' tiny gripper made Franka-like: at 0 its jaws touch (faces at x = 0), and they open outwards.
JAWS_TOUCH_AT_ZERO = handtext.URDF
for side in ("-", ""):
    JAWS_TOUCH_AT_ZERO = JAWS_TOUCH_AT_ZERO.replace(f'xyz="{side}0.02 0 0.005"/><axis xyz="1 0 0"',
                                                    f'xyz="{side}0.0025 0 0.005"/><axis xyz="-1 0 0"')
OPEN_AT_ZERO = handtext.SRDF.replace(
    "<end_effector",
    '<group_state name="open" group="fingers"><joint name="left_joint" value="0"/></group_state>\n  <end_effector')


def test_jaws_touching_at_zero_open_at_their_other_limit(tmp_path: Path) -> None:
    hand = HandModel(*handtext.write_hand(tmp_path, JAWS_TOUCH_AT_ZERO))
    assert (hand.joint["left_joint"].open, hand.joint["left_joint"].closed) == (0.02, 0.0)
    assert hand.joint["right_joint"].open == -0.02  # the mimic follows its leader
    assert list(hand.opened_apart) == ["left_joint"]
    assert "at 0 the tips left_finger–right_finger touch" in hand.opened_apart["left_joint"]
    (pinch,) = [a for a in extract(hand).catalog.actions if isinstance(a, PinchTight)]
    assert pinch.open_distance == pytest.approx(0.04, abs=1e-6)
    assert 0.0 <= pinch.targets["left_joint"] < 1e-3


def test_an_srdf_open_state_wins_over_touching_jaws(tmp_path: Path) -> None:
    hand = HandModel(*handtext.write_hand(tmp_path, JAWS_TOUCH_AT_ZERO, OPEN_AT_ZERO))
    assert hand.joint["left_joint"].open == 0.0 and not hand.opened_apart


def test_jaws_that_touch_at_both_limits_are_left_as_described(tmp_path: Path) -> None:
    always = JAWS_TOUCH_AT_ZERO.replace('box size="0.005 0.01 0.04"', 'box size="0.05 0.01 0.04"')
    hand = HandModel(*handtext.write_hand(tmp_path, always))
    assert hand.joint["left_joint"].open == 0.0 and not hand.opened_apart


# Each jaw of the tiny gripper as a linkage whose loop the URDF cut open: a second bar beside the jaw, touching
# it, driven by the same joint (as the classic Robotiq 2F-85 URDF's outer finger beside its pad).
BARS = handtext.URDF.replace("</robot>", "".join(f"""
  <link name="{side}_outer"><collision><origin xyz="0 0.0099 0.02"/>
    <geometry><box size="0.005 0.01 0.04"/></geometry></collision></link>
  <joint name="{side}_outer_joint" type="prismatic">
    <parent link="palm"/><child link="{side}_outer"/><origin xyz="{x} 0 0.005"/><axis xyz="1 0 0"/>
    <limit lower="{lower}" upper="{upper}" effort="10" velocity="0.05"/>
    <mimic joint="left_joint" multiplier="{m}" offset="0"/>
  </joint>""" for side, x, lower, upper, m in (("left", -0.02, 0, 0.02, 1), ("right", 0.02, -0.02, 0, -1)))
    + "\n</robot>")


def test_inferred_fingers_that_are_bars_of_one_linkage_are_one_finger(tmp_path: Path) -> None:
    (tmp_path / "bars.urdf").write_text(BARS)
    hand = HandModel(tmp_path / "bars.urdf")
    assert [f.name for f in hand.fingers] == ["left", "right"]
    assert dict(hand.choice.dropped) == {
        "left_outer": "a bar of the linkage ending at 'left' (touching it open and halfway closed)",
        "right_outer": "a bar of the linkage ending at 'right' (touching it open and halfway closed)",
    }
    (pinch,) = [a for a in extract(hand).catalog.actions if isinstance(a, PinchTight)]
    assert pinch.elements == ["left", "right"]
    # Jaws that touch at zero only (a Franka hand, inferred) stay two fingers: halfway they are apart.
    (tmp_path / "jaws.urdf").write_text(JAWS_TOUCH_AT_ZERO)
    assert [f.name for f in HandModel(tmp_path / "jaws.urdf").fingers] == ["left", "right"]


def robot(arms: tuple[str, ...], legs: int = 0) -> str:
    """A body with `legs` two-joint legs and a two-joint arm per prefix of `arms`, each arm carrying the tiny
    gripper (its links and joints prefixed): a humanoid, or a quadruped with one arm, in miniature."""
    parts = ['<robot name="body">', '<link name="body"><collision><geometry><box size="0.2 0.1 0.1"/></geometry>'
             '</collision></link>']
    segment = '<collision><geometry><box size="0.02 0.02 0.1"/></geometry></collision>'
    revolute = '<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="10" velocity="1"/>'
    limbs = [(f"{p}arm", f"{p}palm") for p in arms] + [(f"leg{k}", None) for k in range(legs)]
    for n, (limb, end) in enumerate(limbs):
        parts += [f'<link name="{limb}1">{segment}</link>', f'<link name="{limb}2">{segment}</link>',
                  f'<joint name="{limb}_joint1" type="revolute"><parent link="body"/><child link="{limb}1"/>'
                  f'<origin xyz="{0.1 * n} 0 0"/>{revolute}</joint>',
                  f'<joint name="{limb}_joint2" type="revolute"><parent link="{limb}1"/><child link="{limb}2"/>'
                  f'<origin xyz="0 0 0.1"/>{revolute}</joint>']
        if end is not None:
            prefix = end[:-len("palm")]
            gripper = handtext.URDF.split("\n", 2)[2].rsplit("</robot>", 1)[0]
            for name in ("palm", "left_joint", "right_joint", '"left"', '"right"'):
                bare = name.strip('"')
                gripper = gripper.replace(f'"{bare}"', f'"{prefix}{bare}"')
            parts += [gripper, f'<joint name="{prefix}wrist" type="fixed"><parent link="{limb}2"/>'
                               f'<child link="{end}"/><origin xyz="0 0 0.1"/></joint>']
    return "\n".join([*parts, "</robot>"])


def test_a_urdf_of_two_hands_on_arms_asks_which_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A humanoid (Unitree's G1 with two BrainCo hands, no SRDF): its pelvis, where legs and torso branch, is
    no palm; the hands hang below on arms, and which one is meant is for the user to say (--palm)."""
    urdf = tmp_path / "humanoid.urdf"
    urdf.write_text(robot(("l_", "r_"), legs=2))
    with pytest.raises(SeveralHands) as several:
        HandModel(urdf)
    assert str(several.value.problem) == ("several hands below 'body', on arms: palms 'l_palm', 'r_palm'; "
                                         "choose one with --palm LINK")
    hand = HandModel(urdf, palm="r_palm")
    assert (hand.palm, [f.name for f in hand.fingers]) == ("r_palm", ["r_left", "r_right"])
    assert {"r_arm_joint1", "r_arm_joint2", "l_left_joint", "leg0_joint1"} <= set(hand.outside)
    assert cli.main(["extract", str(urdf), "-q"]) == 2
    assert "choose one with --palm LINK" in capsys.readouterr().err
    assert cli.main(["extract", str(urdf), "-q", "--json", "--palm", "l_palm"]) == 0
    catalog = msgspec.json.decode(capsys.readouterr().out)
    assert {tuple(a["elements"]) for a in catalog["actions"] if a["kind"] == "pinch_tight"} == {("l_left", "l_right")}


def test_one_hand_on_an_arm_beside_legs_is_the_hand(tmp_path: Path) -> None:
    """A quadruped with an arm and a gripper: the trunk, where the legs and the arm branch, is no palm either."""
    urdf = tmp_path / "quadruped.urdf"
    urdf.write_text(robot(("g_",), legs=4))
    hand = HandModel(urdf)
    assert (hand.palm, [f.name for f in hand.fingers]) == ("g_palm", ["g_left", "g_right"])


def test_a_joint_named_as_its_link_is_no_ambiguity(tmp_path: Path) -> None:
    """Unitree's G1 with BrainCo hands names a joint and a link `right_thumb_tip`: Pinocchio's frame lookup by
    name alone raised "Several frames match the filter" out of `zee extract`, a traceback."""
    urdf, _ = handtext.write_hand(tmp_path, handtext.URDF.replace('"right_joint"', '"right"'))
    hand = HandModel(urdf)
    assert [f.fingertip for f in hand.fingers] == ["left", "right"]
    assert {n: hand.joint_tips[n] for n in hand.actuated} == {"left_joint": ("left", "right")}


def test_a_joint_the_urdf_locks_is_held_not_actuated(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Equal lower and upper limits (Unitree's BrainCo fingertip joints, 0 and 0): nothing can drive the joint.
    As an actuated joint it made a tip_flex to where it already was, and a HAL joint that never moves."""
    urdf, srdf = handtext.write_hand(tmp_path, handtext.LOCKED_URDF)
    with caplog.at_level("WARNING", logger="zee.model"):
        hand = HandModel(urdf, srdf)
    assert "1 joints have equal lower and upper limits, locked: not actuated, held there: left_pad_joint" in caplog.text
    assert (hand.joint["left_pad_joint"].kind, hand.actuated) == ("passive", ["left_joint"])
    assert hand.full_positions(hand.open_q)[hand.model.joints[hand.model.getJointId("left_pad_joint")].idx_q] \
        == pytest.approx(0.2)
    actions = extract(hand).catalog.actions
    assert all(set(a.targets) == {"left_joint"} for a in actions), [(a.name, a.targets) for a in actions]


def test_a_finger_whose_linkage_branches_near_the_palm_stays_in_the_hand(tmp_path: Path) -> None:
    """An Inspire hand's URDF models its thumb linkage as branches three moving joints, but 4 cm, from the palm:
    no arm carries a hand there, so the palm stays the palm."""
    segment = '<collision><origin xyz="0 0 0.005"/><geometry><box size="0.004 0.004 0.01"/></geometry></collision>'
    revolute = '<axis xyz="0 1 0"/><limit lower="0" upper="1" effort="1" velocity="1"/>'
    links = "".join(f'<link name="{n}">{segment}</link>' for n in ("thumb_a", "thumb_b", "thumb_c", "thumb_bar"))
    joints = "".join(f'<joint name="{child}_joint" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                     f'<origin xyz="0 0 0.01"/>{revolute}</joint>'
                     for parent, child in (("palm", "thumb_a"), ("thumb_a", "thumb_b"), ("thumb_b", "thumb_c"),
                                           ("thumb_b", "thumb_bar")))
    urdf = tmp_path / "thumb.urdf"
    urdf.write_text(handtext.URDF.replace("</robot>", links + joints + "</robot>"))
    hand = HandModel(urdf)
    assert hand.palm == "palm"
    assert {"left", "right", "thumb_c"} <= {f.name for f in hand.fingers}


def test_palm_is_refused_where_it_cannot_apply(tmp_path: Path) -> None:
    urdf, srdf = handtext.write_hand(tmp_path)
    with pytest.raises(HandDescriptionError, match="no such link"):
        HandModel(urdf, palm="wrist")
    with pytest.raises(HandDescriptionError, match="the SRDF names the hand"):
        HandModel(urdf, srdf, palm="palm")


def test_an_srdf_of_macros_that_nothing_calls_is_named_as_such(tmp_path: Path) -> None:
    urdf, _ = handtext.write_hand(tmp_path)
    macros = tmp_path / "hand.srdf.xacro"
    macros.write_text('<robot xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:macro name="hand_srdf" params="">'
                      '<group name="hand"><link name="palm"/></group></xacro:macro></robot>')
    hand = HandModel(urdf, macros)
    assert hand.choice.reason == ("no group at all (a file of xacro macros that nothing calls?): fingers inferred "
                                  "from the URDF")
    assert [f.name for f in hand.fingers] == [f.name for f in HandModel(urdf).fingers]


def test_panda_srdf_hand_group_gets_its_fingers_inferred() -> None:
    hand = wild_model("panda")
    assert hand.choice.end_effector == "hand"
    assert "inferred inside its group 'hand'" in hand.choice.reason
    assert hand.choice.boundary == "panda_link8"


def test_explain_lists_the_arm_as_outside_the_hand(capsys: pytest.CaptureFixture[str]) -> None:
    urdf, srdf = wild_files("panda")
    assert cli.main(["extract", str(urdf), str(srdf), "-q", "--explain"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "outside the hand" in out
    assert all(joint in out for joint in PANDA_ARM)


ARM_GROUP = '<group name="panda_arm"><chain base_link="panda_link0" tip_link="panda_link8"/></group>'
FINGER_GROUPS = ('<group name="left"><chain base_link="panda_hand" tip_link="panda_leftfinger"/></group>'
                 '<group name="right"><chain base_link="panda_hand" tip_link="panda_rightfinger"/></group>')


@pytest.mark.parametrize("groups", [ARM_GROUP, ARM_GROUP.replace(
    '<chain base_link="panda_link0" tip_link="panda_link8"/>', "".join(f'<joint name="{j}"/>' for j in PANDA_ARM))])
def test_an_srdf_with_only_the_arm_group_never_makes_the_arm_a_finger(groups: str, tmp_path: Path) -> None:
    """A MoveIt SRDF written for arm planning (xArm7 + Ability hand in dex-urdf: one `xarm7` group of joints, no
    end effector) names only the arm; the hand hanging below it is found by inference, the arm stays outside."""
    urdf, _ = wild_files("panda")
    srdf = tmp_path / "arm.srdf"
    srdf.write_text(f'<?xml version="1.0"?><robot name="panda">{groups}</robot>')
    hand = HandModel(urdf, srdf)
    assert [f.name for f in hand.fingers] == ["panda_leftfinger", "panda_rightfinger"]
    assert hand.palm == "panda_hand"
    assert hand.outside == PANDA_ARM
    assert "'panda_arm' carry the hand" in hand.choice.reason
    assert not {j for a in extract(hand).catalog.actions for j in a.targets} & set(PANDA_ARM)


def test_a_group_of_both_jaws_joints_without_end_effector_is_the_hand(tmp_path: Path) -> None:
    """MoveIt's Setup Assistant often writes a `gripper` group of the jaws' joints and no end effector (ROBOTIS's
    RH-P12-RN-A): the group branches, so it is a hand's, not one finger from one jaw to the other (that made the
    first jaw the palm and every joint 'outside the hand')."""
    urdf, _ = wild_files("panda")
    srdf = tmp_path / "gripper.srdf"
    srdf.write_text('<?xml version="1.0"?><robot name="panda"><group name="gripper">'
                    '<joint name="panda_finger_joint1"/><joint name="panda_finger_joint2"/></group></robot>')
    hand = HandModel(urdf, srdf)
    assert [f.name for f in hand.fingers] == ["panda_leftfinger", "panda_rightfinger"]
    assert hand.palm == "panda_hand" and hand.outside == PANDA_ARM
    assert "the group 'gripper' branches, a hand's" in hand.choice.reason


def test_finger_groups_beside_an_arm_group_are_the_fingers(tmp_path: Path) -> None:
    urdf, _ = wild_files("panda")
    srdf = tmp_path / "arm_and_fingers.srdf"
    srdf.write_text(f'<?xml version="1.0"?><robot name="panda">{ARM_GROUP}{FINGER_GROUPS}</robot>')
    hand = HandModel(urdf, srdf)
    assert [f.name for f in hand.fingers] == ["left", "right"]
    assert hand.outside == PANDA_ARM
    assert "not 'panda_arm'" in hand.choice.reason


# ----------------------------------------------------------------------------------------------- shadow


@pytest.mark.slow
def test_shadow_through_xacro_defaults_five_fingers_and_no_wrist() -> None:
    hand = wild_model("shadow")
    fingers = {f.name for f in hand.fingers}
    assert len(fingers) == 5 and "rh_thumb" in fingers
    assert hand.choice.end_effector == "rh_manipulator_ee"
    assert {tuple(a.elements) for a in kinds("shadow", Trig)} == {(f,) for f in fingers}
    tight = {tuple(a.elements) for a in kinds("shadow", PinchTight)}
    for finger in fingers - {"rh_thumb"}:
        assert tuple(sorted([finger, "rh_thumb"])) in tight
    assert not targets_of("shadow") & {"rh_WRJ1", "rh_WRJ2"}
    assert hand.outside == ["rh_WRJ2", "rh_WRJ1"]


def test_per_finger_end_effectors_are_fingers_of_one_hand() -> None:
    urdf, srdf = wild_files("shadow")
    hand = HandModel(urdf, srdf, end_effector="rh_fftip_ee")
    assert {f.name for f in hand.fingers} == {f.name for f in wild_model("shadow").fingers}
    assert hand.choice.end_effector is None and "per-finger" in hand.choice.reason
    assert hand.outside == ["rh_WRJ2", "rh_WRJ1"]  # no boundary given: everything above the palm


def test_unknown_end_effector_is_refused_naming_the_known_ones() -> None:
    urdf, srdf = wild_files("shadow")
    with pytest.raises(UnknownEndEffector, match="rh_manipulator_ee"):
        HandModel(urdf, srdf, end_effector="rh_nothing_ee")


# ---------------------------------------------------------------------------------------- robotiq, allegro


def test_robotiq_2f85_xacro_without_srdf() -> None:
    hand = wild_model("robotiq_2f85")
    assert len(hand.fingers) == 2
    assert hand.actuated == ["robotiq_85_left_knuckle_joint"]
    single = kinds("robotiq_2f85", SingleJointMultipleTips)
    assert [(a.name, a.elements) for a in single] == [
        ("single_joint_multiple_tips_2", ["robotiq_85_left_knuckle_joint"])]
    dropped = dict(hand.choice.dropped)  # the inner knuckles are linkage bars, not fingers
    assert set(dropped) == {"robotiq_85_left_inner_knuckle_link", "robotiq_85_right_inner_knuckle_link"}


@pytest.mark.slow
def test_allegro_without_srdf_four_fingers_and_thumb_pinches() -> None:
    hand = wild_model("allegro")
    assert len(hand.fingers) == 4
    thumb = next(f.name for f in hand.fingers if "joint_12.0" in f.chain)  # the thumb's base joint
    tight = {tuple(a.elements) for a in kinds("allegro", PinchTight)}
    others = {f.name for f in hand.fingers} - {thumb}
    assert all(tuple(sorted([thumb, f])) in tight for f in others)
    assert all(hand.joint[j].velocity > 0 for j in hand.actuated)  # velocity="0" means unspecified


# -------------------------------------------------------------------------------------------- zee srdf


@pytest.mark.timeout(600)  # pure CPU: two Shadow extractions took over 120 s on two cores under 4 busy processes
@pytest.mark.parametrize("name", tiered(["panda_no_srdf", "robotiq_2f85", "allegro", "shadow"]))
def test_written_srdf_gives_a_byte_identical_catalog(name: str, tmp_path: Path) -> None:
    urdf, _ = wild_files(name)
    inferred = wild_model(name) if name != "shadow" else HandModel(urdf)
    assert cli.main(["srdf", str(urdf), "-o", str(tmp_path / "hand.srdf")]) == 0
    assert (tmp_path / "hand.srdf").read_text() == inferred.srdf_text
    again = HandModel(urdf, tmp_path / "hand.srdf")
    # The same hand (the written file names its end effector "hand"), and the same SRDF hash.
    assert msgspec.structs.replace(again.info(), end_effector="") == inferred.info()
    first = wild_extraction(name).catalog if name != "shadow" else extract(inferred).catalog
    assert msgspec.json.encode(extract(again).catalog) == msgspec.json.encode(first)


# --------------------------------------------------------------------------------------------- hand id


@pytest.mark.slow
def test_the_hand_id_is_the_robot_name(capsys: pytest.CaptureFixture[str]) -> None:
    urdf, _ = wild_files("allegro")
    assert cli.main(["extract", str(urdf), "-q", "--json"]) == 0
    assert msgspec.json.decode(capsys.readouterr().out)["hand"] == "allegro_hand_right"


def test_missing_wild_corpus_path_skips() -> None:
    assert wild_path("SOURCES.md").is_file()


@pytest.mark.parametrize("name", ["schunk", "robotiq_2f_140", "robotiq_3f", "qbhand", "heri_II", "test_ee",
                                  "two_finger_mimic"])
def test_inference_finds_the_fingertips_the_curated_srdfs_give(name: str) -> None:
    from conftest import corpus_files

    urdf, srdf = corpus_files(name)
    inferred, given = HandModel(urdf), HandModel(urdf, srdf)
    assert sorted(f.fingertip for f in inferred.fingers) == sorted(f.fingertip for f in given.fingers)
    assert inferred.outside == given.outside == []


def test_a_hand_is_checked_against_its_arm_not_the_rest_of_the_robot(tmp_path: Path) -> None:
    """An iCub's hand, hanging at the zero pose of its arm, touched its thigh: the thigh stopped the little finger
    and ruled out three pinches. Where a leg is relative to the hand depends on joints zee holds at an arbitrary
    value; the hand is checked against itself and the arm that carries it (and what is fixed to that arm)."""
    foot = ('<link name="foot"><collision><geometry><box size="0.01 0.01 0.01"/></geometry></collision></link>'
            '<joint name="ankle" type="fixed"><parent link="leg02"/><child link="foot"/>'
            '<origin xyz="-0.1 0 0.125"/></joint>'  # between the jaws of the gripper on the arm, at the zero pose
            '<link name="cover"><collision><geometry><box size="0.01 0.01 0.01"/></geometry></collision></link>'
            '<joint name="cover_joint" type="fixed"><parent link="r_arm1"/><child link="cover"/>'
            '<origin xyz="0 0.05 0"/></joint>')
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(robot(("r_",), legs=1).replace("</robot>", foot + "</robot>"))
    hand = HandModel(urdf, palm="r_palm")
    links = {frozenset(hand.model.frames[hand.geom.geometryObjects[i].parentFrame].name for i in p)
             for p in hand.collision_pairs}
    assert not any("foot" in p or "leg01" in p or "leg02" in p for p in links)
    assert {frozenset(("r_left", "r_arm1")), frozenset(("r_left", "cover"))} <= links  # the arm and its cover stay
    catalog = extract(hand).catalog
    assert [a.elements for a in catalog.actions if isinstance(a, PinchTight)] == [["r_left", "r_right"]]


def test_an_inferred_finger_is_named_after_its_fingertip(tmp_path: Path) -> None:
    """The PR2's right gripper finger ends in a frame, r_gripper_l_finger_tip_frame, hung from its tip link by
    the gripper's own prismatic joint: the finger took the frame's name, the other finger's. A finger is named
    after its fingertip, the last link with geometry on its way."""
    frame = ('<link name="left_frame"/><joint name="left_frame_joint" type="prismatic"><parent link="right"/>'
             '<child link="left_frame"/><axis xyz="1 0 0"/><limit lower="0" upper="0.01" effort="1" velocity="1"/>'
             '</joint>')
    urdf = tmp_path / "frame.urdf"
    urdf.write_text(handtext.URDF.replace("</robot>", frame + "</robot>"))
    hand = HandModel(urdf)
    assert [(f.name, f.fingertip, f.tip_link) for f in hand.fingers] == [
        ("left", "left", "left"), ("right", "right", "left_frame")]


def test_a_joint_that_moves_no_geometry_is_held_not_actuated(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The PR2 gripper's motor slider and screw joints and its gap joint move only geometry-less links (a
    transmission, a frame): as actuated joints they gave a velocity warning nobody could act on, HAL joints that
    move nothing, and lines in the written SRDF. A joint whose mimic followers move geometry does move it."""
    extra = ('<link name="motor"/><joint name="motor_joint" type="continuous"><parent link="palm"/>'
             '<child link="motor"/><axis xyz="0 0 1"/></joint>'
             '<link name="drive"/><joint name="drive_joint" type="prismatic"><parent link="palm"/>'
             '<child link="drive"/><axis xyz="1 0 0"/><limit lower="0" upper="0.02" effort="10" velocity="0.05"/>'
             '</joint>')
    text = handtext.URDF.replace("</robot>", extra + "</robot>").replace(
        '<limit lower="0" upper="0.02" effort="10" velocity="0.05"/>\n  </joint>',
        '<limit lower="0" upper="0.02" effort="10" velocity="0.05"/>\n    <mimic joint="drive_joint"/>\n  </joint>', 1)
    urdf = tmp_path / "transmission.urdf"
    urdf.write_text(text)
    with caplog.at_level("WARNING", logger="zee.model"):
        hand = HandModel(urdf)
    assert "1 joints move no collision geometry (a transmission, a frame): not actuated, held open: motor_joint" \
        in caplog.text
    assert (hand.joint["motor_joint"].kind, hand.actuated) == ("passive", ["drive_joint"])
    assert {n: hand.joint_tips[n] for n in hand.actuated} == {"drive_joint": ("left", "right")}


def test_joints_the_end_effectors_group_leaves_out_are_held(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Kinova's j2n6s300 MoveIt SRDF: its `gripper` group names the three finger joints and links, not the
    fingertip joints (the real fingertips follow passively). zee inferred the fingers inside the group and drove
    the tip joints too (tip_flex to 2.0 rad, in every trig and pinch). A MoveIt hand group says which joints the
    hand moves: the others are held open."""
    urdf_text = handtext.LOCKED_URDF.replace('<limit lower="0.2" upper="0.2" effort="0" velocity="0"/>',
                                             '<limit lower="0" upper="0.5" effort="1" velocity="1"/>')
    srdf_text = """<?xml version="1.0"?>
<robot name="tiny">
  <group name="hand"><link name="palm"/><link name="left"/><link name="right"/><joint name="left_joint"/></group>
  <end_effector name="tiny_hand" parent_link="palm" group="hand"/>
</robot>
"""
    urdf, srdf = handtext.write_hand(tmp_path, urdf_text, srdf_text)
    assert HandModel(urdf).actuated == ["left_joint", "left_pad_joint"]  # without the SRDF: both
    with caplog.at_level("WARNING", logger="zee.model"):
        hand = HandModel(urdf, srdf)
    assert "1 joints of the hand are not in the end effector's group 'hand', held open: left_pad_joint" in caplog.text
    assert (hand.joint["left_pad_joint"].kind, hand.actuated) == ("passive", ["left_joint"])
    # An end effector whose group names none of the hand's moving joints (ROBOTIS's open_manipulator_x.srdf gives
    # its end effector the arm's group) says nothing about them: before, every hand joint was held.
    _, arm_srdf = handtext.write_hand(tmp_path, urdf_text, srdf_text.replace(
        '<link name="left"/><link name="right"/><joint name="left_joint"/>', ""))
    assert HandModel(urdf, arm_srdf).actuated == ["left_joint", "left_pad_joint"]


def test_a_one_body_finger_driven_with_another_is_a_finger_unless_it_touches_it(tmp_path: Path) -> None:
    """The MIA hand's ring and little fingers are one body each, driven by the middle finger's motor (mimics):
    taken for linkage bars (as a Robotiq inner knuckle is), two of its five fingers were dropped. A one-body
    branch driven with a finger of several bodies is a bar only when it touches that finger, open and halfway
    closed; the tiny gripper with a pad on its left jaw became "not a hand"."""
    urdf_text = handtext.LOCKED_URDF.replace('<limit lower="0.2" upper="0.2" effort="0" velocity="0"/>',
                                             '<limit lower="0" upper="0.5" effort="1" velocity="1"/>')
    (tmp_path / "pad.urdf").write_text(urdf_text)
    hand = HandModel(tmp_path / "pad.urdf")
    assert ([f.name for f in hand.fingers], hand.choice.dropped) == (["left_pad", "right"], ())
    # (A bar that touches its finger is still dropped: the Robotiq 2F-140's and 2F-85's inner knuckles, in
    # test_inference_finds_the_fingertips_the_curated_srdfs_give and the wild hands' tests.)


def test_a_gripper_whose_zero_shuts_its_jaws_opens_at_its_other_limit(tmp_path: Path) -> None:
    """Interbotix's jaws are shut at their lower limit and Baxter's at 0, with no SRDF open state: zero clamped
    was taken as open, so their single_joint_multiple_tips "closed" the gripper by opening it. A prismatic joint
    moving several tips opens where they are farthest apart."""
    shut = (handtext.URDF.replace('<origin xyz="-0.02 0 0.005"/><axis xyz="1 0 0"/>',
                                  '<origin xyz="-0.0035 0 0.005"/><axis xyz="-1 0 0"/>')
            .replace('<origin xyz="0.02 0 0.005"/><axis xyz="1 0 0"/>',
                     '<origin xyz="0.0035 0 0.005"/><axis xyz="-1 0 0"/>'))  # 2 mm apart at 0
    (tmp_path / "shut.urdf").write_text(shut)
    hand = HandModel(tmp_path / "shut.urdf")
    assert (hand.open_q.tolist(), hand.closed_q.tolist()) == ([0.02], [0.0])
    assert "left_joint" in hand.opened_apart
    catalog = extract(hand).catalog
    (grip,) = [a for a in catalog.actions if a.name.startswith("single_joint_multiple_tips")]
    assert grip.targets == {"left_joint": 0.0}
    (pinch,) = [a for a in catalog.actions if isinstance(a, PinchLoose)]  # closest at 0, the jaws 2 mm apart
    assert pinch.targets == {"left_joint": pytest.approx(0.0, abs=1e-4)}
