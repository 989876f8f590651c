"""Bad real-world input (issue #12): each a typed error naming file/line where it can, a non-zero exit, and
nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from wildhands import wild_files, wild_path

from zee import cli
from zee.errors import HandDescriptionError, UnknownReference
from zee.model.hand import HandModel
from zee.model.handinput import HandOptions
from zee.model.kintree import NotAHand
from zee.model.packages import PackageIndex, UnresolvedPackage
from zee.model.srdf import NoFingers
from zee.model.xacrofile import BadXacroArgument

BOX = '<collision><geometry><box size="0.01 0.01 0.04"/></geometry></collision>'


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code = cli.main(list(argv))
    return code, " ".join(capsys.readouterr().err.split())


def revolute(name: str, parent: str, child: str, limit: str = '<limit lower="0" upper="1" effort="1" velocity="1"/>',
             offset: float = 0.04) -> str:
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0 0 {offset}"/><axis xyz="1 0 0"/>{limit}</joint>')


def test_unresolvable_package_names_it_and_the_search(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    urdf, _ = wild_files("panda")
    # MoveIt's SRDF xacro includes $(find moveit_resources_panda_moveit_config): no package.xml has that name.
    srdf = wild_path("panda/panda_moveit_config/config/panda_arm_hand.srdf.xacro")
    code, err = run(capsys, "extract", str(urdf), str(srdf), "-q", "-o", str(tmp_path / "out"))
    assert code != 0
    assert "moveit_resources_panda_moveit_config" in err and "searched" in err
    assert f"{srdf}:7" in err  # the line of the $(find ...)
    assert not (tmp_path / "out").exists()


def test_unresolvable_mesh_package_names_the_urdf_line(tmp_path: Path) -> None:
    urdf = tmp_path / "hand.urdf"
    urdf.write_text('<robot name="r">\n<link name="a">\n'
                    '<collision><geometry><mesh filename="package://nowhere_pkg/m.stl"/></geometry></collision>\n'
                    '</link>\n</robot>\n')
    with pytest.raises(UnresolvedPackage, match="nowhere_pkg") as caught:
        HandModel(urdf)
    assert (caught.value.file, caught.value.line) == (str(urdf), 3)


@pytest.mark.parametrize("arg, words", [("prefix", "NAME:=VALUE"), ("no_such_arg:=1", "no_such_arg")])
def test_bad_xacro_arg(capsys: pytest.CaptureFixture[str], tmp_path: Path, arg: str, words: str) -> None:
    urdf, _ = wild_files("robotiq_2f85")
    code, err = run(capsys, "extract", str(urdf), "-q", "--xacro-arg", arg, "-o", str(tmp_path / "out"))
    assert code != 0 and words in err
    assert not (tmp_path / "out").exists()


def test_undeclared_xacro_arg_lists_the_declared_ones() -> None:
    urdf, _ = wild_files("robotiq_2f85")
    with pytest.raises(BadXacroArgument, match="com_port"):
        HandModel(urdf, xacro_args={"typo": "1"})


def test_an_xacro_arg_without_value_asks_for_it(tmp_path: Path) -> None:
    top = tmp_path / "hand.urdf.xacro"
    top.write_text('<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro"><link name="$(arg palm)"/></robot>')
    with pytest.raises(BadXacroArgument, match="--xacro-arg palm:=VALUE"):
        HandModel(top)


def test_the_same_xacro_files_give_the_same_hash_however_spelled(monkeypatch: pytest.MonkeyPatch) -> None:
    urdf, _ = wild_files("robotiq_2f85")
    monkeypatch.chdir(urdf.parent)
    assert HandModel(urdf.name).urdf_sha256 == HandModel(urdf).urdf_sha256


def test_xacro_args_reach_the_srdf() -> None:
    urdf, srdf = wild_files("shadow")
    # Another hand name renames the whole-hand group; the fingers stay.
    hand = HandModel(urdf, srdf, xacro_args={"hand_name": "my_hand"})
    assert len(hand.fingers) == 5


def test_unknown_end_effector(capsys: pytest.CaptureFixture[str]) -> None:
    urdf, srdf = wild_files("panda")
    code, err = run(capsys, "extract", str(urdf), str(srdf), "-q", "--end-effector", "gripper")
    assert code != 0 and "gripper" in err and "hand" in err


def test_a_tree_that_never_branches_is_not_a_hand(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(f'<robot name="arm"><link name="base">{BOX}</link><link name="l1">{BOX}</link>'
                    f'<link name="l2">{BOX}</link>{revolute("j1", "base", "l1")}{revolute("j2", "l1", "l2")}</robot>')
    with pytest.raises(NotAHand, match="base -> l1 -> l2"):
        HandModel(urdf)
    code, err = run(capsys, "srdf", str(urdf), "-o", str(tmp_path / "arm.srdf"))
    assert code != 0 and "not a hand" in err
    assert not (tmp_path / "arm.srdf").exists()


def _chain(prefix: str, parent: str, joints: int, offset: float = 0.04) -> tuple[list[str], list[str]]:
    """Links and revolute joints of a chain of `joints` links below `parent`, named prefix1, prefix2, ..."""
    links = [f"{prefix}{k}" for k in range(1, joints + 1)]
    return ([f'<link name="{link}">{BOX}</link>' for link in links],
            [revolute(f"{link}_joint", above, link, offset=offset)
             for above, link in zip([parent, *links[:-1]], links, strict=True)])


def test_a_robot_with_arms_and_no_hand_is_not_a_hand(tmp_path: Path) -> None:
    """A torso with two six-joint arms and a one-joint head (Baxter without grippers, iCub's Gazebo model): its
    arms are no fingers. The same with five-joint chains, or seven-joint chains 1 cm apart (a PAL Hey5 finger's
    cut linkage), is a hand's fingers: a finger has up to five joints, or is short."""
    def robot(arm_joints: int, offset: float = 0.04) -> Path:
        parts = [_chain(f"{side}_", "torso", arm_joints, offset) for side in ("left", "right")]
        parts.append(_chain("head", "torso", 1))
        urdf = tmp_path / f"robot{arm_joints}_{offset}.urdf"
        urdf.write_text(f'<robot name="robot"><link name="torso">{BOX}</link>'
                        + "".join(x for links, joints in parts for x in links + joints) + "</robot>")
        return urdf

    with pytest.raises(NotAHand, match=r"left_6, right_6: arms, not fingers: more than 5 actuated joints over "
                                       r"15 cm or more from 'torso' to each"):
        HandModel(robot(6))
    assert sorted(f.name for f in HandModel(robot(5)).fingers) == ["head1", "left_5", "right_5"]
    assert sorted(f.name for f in HandModel(robot(7, 0.01)).fingers) == ["head1", "left_7", "right_7"]


def test_srdf_group_naming_a_missing_joint(tmp_path: Path) -> None:
    urdf, _ = wild_files("panda")
    srdf = tmp_path / "panda.srdf"
    srdf.write_text('<robot name="panda">\n  <group name="hand">\n    <link name="panda_hand"/>\n'
                    '    <joint name="panda_finger_joint9"/>\n  </group>\n</robot>\n')
    with pytest.raises(UnknownReference, match="panda_finger_joint9") as caught:
        HandModel(urdf, srdf)
    assert (caught.value.file, caught.value.line) == (str(srdf), 4)


def test_a_joint_without_limit_is_named_with_its_line(tmp_path: Path) -> None:
    urdf = tmp_path / "hand.urdf"
    joints = revolute("left", "palm", "a") + "\n" + revolute("right", "palm", "b", limit="")
    urdf.write_text(f'<robot name="r">\n<link name="palm">{BOX}</link>\n<link name="a">{BOX}</link>\n'
                    f'<link name="b">{BOX}</link>\n{joints}\n</robot>\n')
    with pytest.raises(HandDescriptionError, match="right") as caught:
        HandModel(urdf)
    assert (caught.value.line, caught.value.element) == (6, "joint 'right'")


# ---------------------------------------------------------------------------------- package resolution


def package(directory: Path, name: str) -> Path:
    directory.mkdir(parents=True)
    (directory / "package.xml").write_text(f"<package format='3'><name>{name}</name></package>")
    return directory


def test_packages_resolve_by_their_package_xml_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    where = package(tmp_path / "ws" / "src" / "some_folder", "real_name")
    far = tmp_path / "elsewhere" / "a" / "b" / "c" / "d" / "hand.urdf"
    assert PackageIndex.from_env().find("real_name", far) is None
    assert PackageIndex.from_env([tmp_path / "ws"]).find("real_name", far) == where
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "ws"))
    assert PackageIndex.from_env().find("real_name", far) == where
    monkeypatch.delenv("ROS_PACKAGE_PATH")
    share = tmp_path / "install" / "share" / "real_name"
    share.mkdir(parents=True)
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "install"))
    assert PackageIndex.from_env().find("real_name", far) == share
    # --package-path comes first
    assert PackageIndex.from_env([tmp_path / "ws"]).find("real_name", far) == where


def test_the_search_around_the_file_is_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    sibling = package(tmp_path / "ws" / "other_pkg", "other")
    near = tmp_path / "ws" / "my_pkg" / "urdf" / "hand.urdf"  # other_pkg is a sibling of an ancestor
    assert PackageIndex.from_env().find("other", near) == sibling
    deep = tmp_path / "ws" / "my_pkg" / "a" / "b" / "c" / "d" / "hand.urdf"
    assert PackageIndex.from_env().find("other", deep) is None
    with pytest.raises(UnresolvedPackage, match="--package-path"):
        PackageIndex.from_env().resolve("other", "x.stl", deep)


def test_find_in_xacro_resolves_through_the_index(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    lib = package(tmp_path / "lib" / "folder", "finger_lib")
    (lib / "finger.xacro").write_text(
        '<robot xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:macro name="finger" params="n">'
        f'<link name="${{n}}">{BOX}</link>' + revolute("${n}_joint", "palm", "${n}") + "</xacro:macro></robot>")
    top = tmp_path / "hand" / "hand.urdf.xacro"
    top.parent.mkdir()
    top.write_text('<robot name="two" xmlns:xacro="http://www.ros.org/wiki/xacro">'
                   '<xacro:arg name="second" default="right"/>'
                   '<xacro:include filename="$(find finger_lib)/finger.xacro"/>'
                   f'<link name="palm">{BOX}</link><xacro:finger n="left"/><xacro:finger n="$(arg second)"/></robot>')
    with pytest.raises(UnresolvedPackage, match="finger_lib"):
        HandModel(top)
    hand = HandModel(top, packages=PackageIndex.from_env([tmp_path / "lib"]), xacro_args={"second": "other"})
    assert [f.name for f in hand.fingers] == ["left", "other"]


# ------------------------------------------------------------------------------------ no silent empty result


def test_no_fingers_says_which_end_effectors_were_examined(capsys: pytest.CaptureFixture[str],
                                                           tmp_path: Path) -> None:
    urdf, _ = wild_files("panda")
    srdf = tmp_path / "panda.srdf"
    # Its parent group is the arm: the arm chain is not taken for a finger of a per-finger end effector.
    srdf.write_text('<robot name="panda"><group name="left"><link name="panda_leftfinger"/></group>'
                    '<group name="arm"><chain base_link="panda_link0" tip_link="panda_link8"/></group>'
                    '<end_effector name="just_left" group="left" parent_group="arm"/></robot>')
    with pytest.raises(NoFingers, match="'just_left': its group 'left' has no finger subgroups, and not a hand"):
        HandModel(urdf, srdf)
    code, err = run(capsys, "extract", str(urdf), str(srdf), "-q", "-o", str(tmp_path / "out"))
    assert code != 0 and "just_left" in err
    assert not (tmp_path / "out").exists()


def test_no_actions_is_an_error_not_an_empty_catalog(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # Two rigid prongs (no joint moves them) and one moving joint that carries no finger.
    urdf = tmp_path / "prongs.urdf"
    fixed = '<joint name="{0}" type="fixed"><parent link="palm"/><child link="{1}"/></joint>'
    urdf.write_text(f'<robot name="prongs"><link name="palm">{BOX}</link><link name="a">{BOX}</link>'
                    f'<link name="b">{BOX}</link><link name="knob">{BOX}</link>'
                    + fixed.format("ja", "a") + fixed.format("jb", "b") + revolute("spin", "palm", "knob")
                    + "</robot>")
    srdf = tmp_path / "prongs.srdf"
    srdf.write_text('<robot name="prongs"><group name="fa"><chain base_link="palm" tip_link="a"/></group>'
                    '<group name="fb"><chain base_link="palm" tip_link="b"/></group>'
                    '<group name="hand"><group name="fa"/><group name="fb"/></group>'
                    '<end_effector name="hand" group="hand"/></robot>')
    code, err = run(capsys, "extract", str(urdf), str(srdf), "-q", "-o", str(tmp_path / "out"))
    assert code != 0
    assert "no actions" in err and "fa" in err and "no actuated joint moves only this finger" in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- the same options everywhere


@pytest.mark.parametrize("module", ["services.extractor.service", "services.hal_dummy.service",
                                    "services.hal_heri.service", "services.hal_mujoco.service",
                                    "services.hal_robotiq.service"])
def test_services_take_the_hand_input_options(module: str) -> None:
    import importlib

    service = importlib.import_module(module)
    parser = service.build_parser()
    options = HandOptions(("a", "b"), ("x:=1", "y:=two"), "ee", "palm_link")
    hand = [] if module.endswith("hal_heri.service") else ["h=hand.urdf"]
    assert HandOptions.from_args(parser.parse_args([*hand, *options.argv()])) == options
