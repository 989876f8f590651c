"""Every bad hand description: a clear typed error naming the file, non-zero exit, and no output written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from handtext import SRDF, URDF, box_stl, write_hand

from zee import errors
from zee.model.hand import HandModel

MESH = '<mesh filename="meshes/missing_tip.stl"/>'
CASES: dict[str, tuple[str, str, type[errors.ZeeError], str]] = {
    "xml syntax": (URDF.replace("</joint>", "", 1), SRDF, errors.XmlSyntaxError, "tiny.urdf:17"),
    "srdf unknown link": (URDF, SRDF.replace('tip_link="left"', 'tip_link="lefty"'), errors.UnknownReference,
                          "names link 'lefty'"),
    "srdf unknown joint": (URDF, SRDF.replace("</robot>", '<passive_joint name="nope"/></robot>'),
                           errors.UnknownReference, "names joint 'nope'"),
    "no actuated joint": (URDF.replace('type="prismatic">\n    <parent link="palm"/><child link="left"/>',
                                       'type="fixed">\n    <parent link="palm"/><child link="left"/>')
                          .replace('joint="left_joint"', 'joint="right_joint"'),
                          SRDF, errors.HandDescriptionError, ""),
    "mimic cycle": (URDF.replace('<limit lower="0" upper="0.02" effort="10" velocity="0.05"/>',
                                 '<limit lower="0" upper="0.02" effort="10" velocity="0.05"/>'
                                 '<mimic joint="right_joint"/>'), SRDF, errors.MimicCycle, "right_joint -> left_joint"),
    "bad nlFunPos": (URDF.replace('multiplier="-1" offset="0"', 'nlFunPos="__import__(\'os\').system(\'true\')"'),
                     SRDF, errors.BadExpression, "nlFunPos"),
    "bad nlFunPos syntax": (URDF.replace('multiplier="-1" offset="0"', 'nlFunPos="0.3*(x + 1"'),
                            SRDF, errors.BadExpression, "not an expression"),
    "missing mesh": (URDF.replace('<box size="0.005 0.01 0.04"/>', MESH, 1), SRDF, errors.MissingMesh,
                     "missing_tip.stl"),
    "srdf not xml": (URDF, "<robot><group>", errors.XmlSyntaxError, "tiny.srdf"),
    # A Barrett BH282 description joins its hand to the base twice; Pinocchio built the hand's subtree twice and
    # zee crashed on the duplicated joint names.
    "link with two parents": (URDF.replace("</robot>", '<joint name="again" type="fixed"><parent link="palm"/>'
                                           '<child link="left"/></joint></robot>'), SRDF, errors.HandDescriptionError,
                              "link 'left' is the child of two joints, 'left_joint' and 'again'"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_description_raises_typed_error(case: str, tmp_path: Path) -> None:
    urdf, srdf, error, text = CASES[case]
    with pytest.raises(error) as info:
        HandModel(*write_hand(tmp_path, urdf, srdf))
    assert text in str(info.value)
    assert info.value.file is not None


TIP_MESH = '<mesh filename="tip.stl"/>'


@pytest.mark.parametrize(("content", "says"), [
    (b"", "is empty"),
    (b"version https://git-lfs.github.com/spec/v1\noid sha256:4d7a\nsize 68684\n",
     "is a Git LFS pointer, not the mesh: run `git lfs pull` in its repository"),
])
def test_a_mesh_file_without_a_mesh_inside_says_why(content: bytes, says: str, tmp_path: Path) -> None:
    """A checkout without `git lfs pull` leaves pointer files where the meshes should be: Pinocchio's own
    error ("File is empty", or a parse failure) did not say so."""
    (tmp_path / "tip.stl").write_bytes(content)
    with pytest.raises(errors.MissingMesh) as info:
        HandModel(*write_hand(tmp_path, URDF.replace('<box size="0.005 0.01 0.04"/>', TIP_MESH, 1), SRDF))
    assert f"mesh file 'tip.stl' ({tmp_path / 'tip.stl'}) {says}" in str(info.value)


def test_an_absolute_mesh_path_of_another_machine_is_found_in_its_package_here(tmp_path: Path) -> None:
    """A URDF generated elsewhere names meshes where that machine installed them (ROS's
    `install/<pkg>/share/<pkg>/...`); the package found here holds them under the same path."""
    package = tmp_path / "src" / "tiny_description"
    (package / "meshes").mkdir(parents=True)
    (package / "package.xml").write_text("<package format='3'><name>tiny_description</name></package>")
    (package / "meshes" / "tip.stl").write_text(box_stl((0.005, 0.01, 0.04)))
    elsewhere = "file:///home/someone/ws/install/tiny_description/share/tiny_description/meshes/tip.stl"
    urdf = URDF.replace('<box size="0.005 0.01 0.04"/>', f'<mesh filename="{elsewhere}"/>', 1)
    hand = HandModel(*write_hand(package, urdf, SRDF))
    assert [g.meshPath for g in hand.geom.geometryObjects if g.meshPath.endswith(".stl")] == [
        str(package / "meshes" / "tip.stl")]
    with pytest.raises(errors.MissingMesh, match="not found"):  # not there either: the path as written
        HandModel(*write_hand(package, urdf.replace("meshes/tip.stl", "meshes/gone.stl"), SRDF))


def test_no_actuated_joint_is_its_own_error(tmp_path: Path) -> None:
    urdf = URDF.replace('type="prismatic"', 'type="fixed"')
    with pytest.raises(errors.NoActuatedJoint):
        HandModel(*write_hand(tmp_path, urdf.replace('<mimic joint="left_joint" multiplier="-1" offset="0"/>', "")))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(errors.MissingFile) as info:
        HandModel(tmp_path / "nothing.urdf", tmp_path / "nothing.srdf")
    assert "nothing.urdf" in str(info.value)


@pytest.mark.process
@pytest.mark.parametrize("case", ["xml syntax", "missing mesh", "mimic cycle", "link with two parents"])
def test_cli_exits_nonzero_and_writes_nothing(case: str, tmp_path: Path) -> None:
    urdf, srdf, _, text = CASES[case]
    paths = write_hand(tmp_path, urdf, srdf)
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "zee.cli", "extract", *map(str, paths), "-o", str(out), "-q"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert run.stderr.startswith("zee: error: ") and text in run.stderr
    assert "Traceback" not in run.stderr
    assert not out.exists()


@pytest.mark.process
def test_cli_missing_file_names_it(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "zee.cli", "extract", str(tmp_path / "a.urdf"), str(tmp_path / "b.srdf")]
    run = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "a.urdf" in run.stderr and "file not found" in run.stderr


def test_xacro_input_is_expanded(tmp_path: Path) -> None:
    """A .xacro description (a macro for the two fingers) loads like the URDF it expands to."""
    finger = URDF[URDF.index('  <link name="left">'):URDF.index('  <joint name="left_joint"')]
    macro = """<xacro:macro name="finger" params="side x lower upper">
    <joint name="${side}_joint" type="prismatic">
      <parent link="palm"/><child link="${side}"/><origin xyz="${x} 0 0.005"/><axis xyz="1 0 0"/>
      <limit lower="${lower}" upper="${upper}" effort="10" velocity="0.05"/>
    </joint>
  </xacro:macro>"""
    xacro_text = (
        '<?xml version="1.0"?>\n<robot name="tiny" xmlns:xacro="http://www.ros.org/wiki/xacro">\n'
        '  <link name="palm"><collision><geometry><box size="0.04 0.02 0.01"/></geometry></collision></link>\n'
        f"{finger}  {macro}\n"
        '  <xacro:finger side="left" x="-0.02" lower="0" upper="0.02"/>\n'
        '  <xacro:finger side="right" x="0.02" lower="-0.02" upper="0"/>\n'
        "</robot>\n"
    )
    path = tmp_path / "tiny.urdf.xacro"
    path.write_text(xacro_text)
    _, srdf = write_hand(tmp_path)
    hand = HandModel(path, srdf)
    assert hand.actuated == ["left_joint", "right_joint"]
    assert [f.name for f in hand.fingers] == ["left_finger", "right_finger"]
    broken = tmp_path / "broken.xacro"
    broken.write_text(xacro_text.replace('side="right"', 'sid="right"'))
    with pytest.raises(errors.XmlSyntaxError, match="xacro failed"):
        HandModel(broken, srdf)


def test_the_open_state_is_the_srdfs_and_an_unknown_one_is_refused(tmp_path: Path) -> None:
    """Kinova's MoveIt SRDF names its open state "Open": the default "open" takes it (before, the open pose
    silently came from the limits). A name the SRDF lacks was silently ignored; now it is an error naming them."""
    srdf = SRDF.replace("</robot>", '<group_state name="Open" group="fingers"><joint name="left_joint" value="0.005"/>'
                        '</group_state><group_state name="Close" group="fingers"><joint name="left_joint" '
                        'value="0.02"/></group_state></robot>')
    paths = write_hand(tmp_path, URDF, srdf)
    assert HandModel(*paths).open_q.tolist() == [0.005]
    assert HandModel(*paths, open_state="Close").open_q.tolist() == [0.02]
    with pytest.raises(errors.HandDescriptionError) as unknown:
        HandModel(*paths, open_state="nosuch")
    assert unknown.value.problem == ("--open-state nosuch: the SRDF has no group_state of that name "
                                     "(it has: Close, Open)")
    with pytest.raises(errors.HandDescriptionError, match="there is no SRDF to take it from"):
        HandModel(paths[0], None, open_state="Close")


def test_a_xacro_file_of_macros_only_says_so(tmp_path: Path) -> None:
    """Schunk's sdh.urdf.xacro only defines the SDH's macro (a robot's file calls it): Pinocchio said "No name
    given for the robot" (EZGripper's articulated files: "No link elements found"), which says nothing of that."""
    (tmp_path / "gripper.urdf.xacro").write_text(
        '<?xml version="1.0"?>\n<robot xmlns:xacro="http://www.ros.org/wiki/xacro">\n'
        '  <xacro:macro name="gripper" params="prefix"><link name="${prefix}palm"/></xacro:macro>\n</robot>\n')
    with pytest.raises(errors.HandDescriptionError) as info:
        HandModel(tmp_path / "gripper.urdf.xacro")
    assert info.value.problem == ("no <link> in it (a file of xacro macros that nothing calls? Give the file that "
                                  "calls them)")
