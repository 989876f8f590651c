"""A tiny two-finger hand as text, for tests that need to break a description in one precise way."""

from __future__ import annotations

from pathlib import Path

URDF = """<?xml version="1.0"?>
<robot name="tiny">
  <link name="palm"><collision><geometry><box size="0.04 0.02 0.01"/></geometry></collision></link>
  <link name="left"><collision><origin xyz="0 0 0.02"/>
    <geometry><box size="0.005 0.01 0.04"/></geometry></collision></link>
  <link name="right"><collision><origin xyz="0 0 0.02"/>
    <geometry><box size="0.005 0.01 0.04"/></geometry></collision></link>
  <joint name="left_joint" type="prismatic">
    <parent link="palm"/><child link="left"/><origin xyz="-0.02 0 0.005"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.02" effort="10" velocity="0.05"/>
  </joint>
  <joint name="right_joint" type="prismatic">
    <parent link="palm"/><child link="right"/><origin xyz="0.02 0 0.005"/><axis xyz="1 0 0"/>
    <limit lower="-0.02" upper="0" effort="10" velocity="0.05"/>
    <mimic joint="left_joint" multiplier="-1" offset="0"/>
  </joint>
</robot>
"""

SRDF = """<?xml version="1.0"?>
<robot name="tiny">
  <group name="left_finger"><chain base_link="palm" tip_link="left"/></group>
  <group name="right_finger"><chain base_link="palm" tip_link="right"/></group>
  <group name="fingers"><group name="left_finger"/><group name="right_finger"/></group>
  <end_effector name="tiny_hand" parent_link="palm" group="fingers"/>
</robot>
"""


# The tiny hand with a pad on its left jaw on a joint the URDF locks (lower = upper, as Unitree's BrainCo hands give
# their fingertip joints): a joint nothing can drive.
LOCKED_URDF = URDF.replace("</robot>", """  <link name="left_pad"><collision><origin xyz="0 0 0.045"/>
    <geometry><box size="0.004 0.01 0.005"/></geometry></collision></link>
  <joint name="left_pad_joint" type="revolute">
    <parent link="left"/><child link="left_pad"/><axis xyz="0 1 0"/>
    <limit lower="0.2" upper="0.2" effort="0" velocity="0"/>
  </joint>
</robot>
""")


def write_hand(directory: Path, urdf: str = URDF, srdf: str = SRDF) -> tuple[Path, Path]:
    urdf_path, srdf_path = directory / "tiny.urdf", directory / "tiny.srdf"
    urdf_path.write_text(urdf)
    srdf_path.write_text(srdf)
    return urdf_path, srdf_path


# A LEAP-like corner of real descriptions in one small gripper: jaw `a` carries a tip of a mesh and a box (coal
# takes no negative margin between them), its limit says velocity="0" effort="0" (Allegro) and a pad follows it
# as a mimic joint with a narrower range than the leader would drive it to; jaw `b` gives no effort and ends in
# a continuous joint without any <limit>.
MIXED_URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="palm"><collision><geometry><box size="0.06 0.02 0.01"/></geometry></collision></link>
  <link name="a_tip">
    <collision><origin xyz="0 0 0.02"/><geometry><mesh filename="tip.stl"/></geometry></collision>
    <collision><origin xyz="0 0 0.045"/><geometry><box size="0.006 0.01 0.01"/></geometry></collision>
  </link>
  <link name="a_pad"><collision><geometry><box size="0.002 0.002 0.002"/></geometry></collision></link>
  <link name="b_base"/>
  <link name="b_tip"><collision><origin xyz="0 0 0.02"/>
    <geometry><box size="0.006 0.01 0.04"/></geometry></collision></link>
  <joint name="a_joint" type="prismatic">
    <parent link="palm"/><child link="a_tip"/><origin xyz="-0.025 0 0.005"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.025" effort="0" velocity="0"/>
  </joint>
  <joint name="a_pad_joint" type="prismatic">
    <parent link="a_tip"/><child link="a_pad"/><origin xyz="-0.01 0 0.01"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="0.005" effort="1" velocity="1"/>
    <mimic joint="a_joint" multiplier="1" offset="0"/>
  </joint>
  <joint name="b_joint" type="prismatic">
    <parent link="palm"/><child link="b_base"/><origin xyz="0.025 0 0.005"/><axis xyz="1 0 0"/>
    <limit lower="-0.025" upper="0" effort="0" velocity="0.05"/>
  </joint>
  <joint name="b_spin" type="continuous">
    <parent link="b_base"/><child link="b_tip"/><axis xyz="0 0 1"/>
  </joint>
</robot>
"""

MIXED_SRDF = """<?xml version="1.0"?>
<robot name="mixed">
  <group name="a"><chain base_link="palm" tip_link="a_tip"/></group>
  <group name="b"><chain base_link="palm" tip_link="b_tip"/></group>
  <group name="jaws"><group name="a"/><group name="b"/></group>
  <end_effector name="mixed_hand" parent_link="palm" group="jaws"/>
  <disable_collisions link1="a_tip" link2="a_pad" reason="Adjacent"/>
</robot>
"""


def box_stl(size: tuple[float, float, float]) -> str:
    """An ASCII STL box centred on the origin (12 triangles)."""
    x, y, z = (s / 2 for s in size)
    v = [(sx * x, sy * y, sz * z) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    lines = ["solid box"]
    for face in faces:
        lines += ["facet normal 0 0 0", "outer loop", *(f"vertex {' '.join(map(str, v[i]))}" for i in face),
                  "endloop", "endfacet"]
    return "\n".join([*lines, "endsolid box", ""])


def write_mixed_hand(directory: Path) -> tuple[Path, Path]:
    (directory / "tip.stl").write_text(box_stl((0.006, 0.01, 0.04)))
    urdf_path, srdf_path = directory / "mixed.urdf", directory / "mixed.srdf"
    urdf_path.write_text(MIXED_URDF)
    srdf_path.write_text(MIXED_SRDF)
    return urdf_path, srdf_path
