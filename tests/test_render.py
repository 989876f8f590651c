"""`zee render`: contact sheets of every action, drawn offscreen, deterministic to the byte."""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, extraction, load_hand, tiered
from handtext import URDF, box_stl, write_hand
from PIL import Image
from wildhands import wild_model

from zee import render
from zee.catalog.files import write_catalog
from zee.errors import ZeeError
from zee.extraction.extract import extract
from zee.hands import bundled
from zee.model.hand import HandModel

# Every bundled hand; from the corpus the two big mesh hands (SCHUNK SVH: DAE, HERI II: STL with non-linear
# mimics) and two primitive ones. The Robotiq and qb hands draw the same way and would only add time.
HANDS = [f"bundled:{n}" for n in bundled()] + ["schunk", "heri_II", "test_ee_spread", "two_finger_mimic"]
PANEL = np.array([0xF4, 0xF6, 0xF9])


def decode(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def tiles(png: bytes, count: int) -> list[np.ndarray]:
    image = decode(png)
    return [image[top:bottom, left:right] for left, top, right, bottom in render.tile_boxes(count)]


def drawn_fraction(tile: np.ndarray) -> float:
    """Share of the tile's pixels that are not the empty panel."""
    return float(np.mean(np.abs(tile - PANEL).sum(axis=2) > 40))


@pytest.fixture(scope="module")
def sheets() -> dict[str, bytes]:
    return {}


def sheet(name: str, cache: dict[str, bytes]) -> bytes:
    if name not in cache:
        cache[name] = render.render_sheet(load_hand(name), extraction(name).catalog)
    return cache[name]


@pytest.mark.parametrize("name", tiered(HANDS))
def test_every_tile_shows_the_hand_at_the_expected_size(name: str, sheets: dict[str, bytes]) -> None:
    actions = extraction(name).catalog.actions
    png = sheet(name, sheets)
    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG"
    assert image.size == render.sheet_size(len(actions))
    for action, tile in zip(actions, tiles(png, len(actions)), strict=True):
        # The hand fills a good part of its frame: neither blank nor a solid block.
        assert 0.04 < drawn_fraction(tile) < 0.9, (name, action.name, action.elements)


def test_tiles_differ_between_actions_that_move_different_joints(sheets: dict[str, bytes]) -> None:
    name = "bundled:five_finger"
    actions = extraction(name).catalog.actions
    drawn = tiles(sheet(name, sheets), len(actions))
    compared = 0
    for (a, ta), (b, tb) in combinations(zip(actions, drawn, strict=True), 2):
        if set(a.targets) == set(b.targets):
            continue
        changed = float(np.mean(np.abs(ta - tb).sum(axis=2) > 40))
        assert changed > 0.003, f"{a.name} {a.elements} and {b.name} {b.elements} look the same"
        compared += 1
    assert compared > 200


def test_a_moved_finger_is_drawn_where_it_moved(sheets: dict[str, bytes]) -> None:
    """The tip highlight follows the finger: trig index and trig thumb put it in different places."""
    name = "bundled:five_finger"
    actions = extraction(name).catalog.actions
    drawn = dict(zip([(a.name, tuple(a.elements)) for a in actions], tiles(sheet(name, sheets), len(actions)),
                     strict=True))

    def tip_centre(tile: np.ndarray) -> np.ndarray:
        orange = (tile[..., 0] > 180) & (tile[..., 1] > 70) & (tile[..., 1] < 170) & (tile[..., 2] < 90)
        assert orange.sum() > 20
        return np.argwhere(orange).mean(axis=0)

    index, thumb = tip_centre(drawn[("trig", ("index",))]), tip_centre(drawn[("trig", ("thumb",))])
    assert np.linalg.norm(index - thumb) > 30  # pixels


@pytest.mark.process
def test_same_input_same_bytes_in_process_and_from_the_command_line(tmp_path: Path) -> None:
    urdf, srdf = bundled()["three_finger"]
    first = render.render_sheet(load_hand("bundled:three_finger"), extraction("bundled:three_finger").catalog)
    second = render.render_sheet(HandModel(urdf, srdf), extraction("bundled:three_finger").catalog)
    assert first == second
    # A fresh interpreter with another hash seed extracts again (no --catalog) and must still agree.
    out = tmp_path / "sheet.png"
    env = {**os.environ, "PYTHONHASHSEED": "12345", "MPLCONFIGDIR": str(tmp_path / "mpl")}
    done = subprocess.run([sys.executable, "-m", "zee.render", str(urdf), str(srdf), "-o", str(out)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert out.read_bytes() == first


@pytest.mark.slow
def test_mesh_hand_is_deterministic_and_decimated_within_budget(sheets: dict[str, bytes]) -> None:
    hand = load_hand("heri_II")
    meshes = render.hand_meshes(hand, render.SHEET_BUDGET)
    original = sum(render.shape_mesh(g.geometry).size for g in hand.geom.geometryObjects)
    drawn = sum(m.size for m in meshes if m is not None)
    assert original > 30_000 and drawn <= render.SHEET_BUDGET
    assert render.render_sheet(hand, extraction("heri_II").catalog) == sheet("heri_II", sheets)


def test_decimation_keeps_the_shape() -> None:
    hand = load_hand("schunk")
    big = max((render.shape_mesh(g.geometry) for g in hand.geom.geometryObjects), key=lambda m: m.size)
    small = render.decimate(big, 600)
    assert 150 <= small.size <= 600 < big.size
    lo, hi = big.vertices.min(axis=0), big.vertices.max(axis=0)
    tolerance = 0.08 * np.max(hi - lo)  # clusters are merged at their mean, so the box shrinks a little
    assert np.allclose(small.vertices.min(axis=0), lo, atol=tolerance)
    assert np.allclose(small.vertices.max(axis=0), hi, atol=tolerance)
    assert render.decimate(big, 600).faces.tolist() == small.faces.tolist()


def test_single_action_image_and_catalog_file(tmp_path: Path) -> None:
    name = "bundled:five_finger"
    hand, catalog = load_hand(name), extraction(name).catalog
    pinch = render.select_action(catalog, "pinch_tight", ["thumb", "index"])
    png = render.render_action(hand, pinch)
    image = decode(png)
    assert image.shape[:2] == (render.SINGLE_PX[1], render.SINGLE_PX[0])
    red = (image[..., 0] > 170) & (image[..., 1] < 60) & (image[..., 2] < 70)
    assert red.sum() > 30  # the contact point and normal are drawn

    # From a catalog file, through the command line's code path, to the same bytes.
    catalog_file = write_catalog(catalog, tmp_path)[0]
    out = tmp_path / "pinch.png"
    assert render.main([*map(str, bundled()["five_finger"]), "--catalog", str(catalog_file), "--action",
                        "pinch_tight", "--elements", "index", "thumb", "-o", str(out)]) == 0
    assert out.read_bytes() == png


def test_ambiguous_or_unknown_actions_are_refused() -> None:
    catalog = extraction("bundled:five_finger").catalog
    with pytest.raises(ZeeError, match="variants"):
        render.select_action(catalog, "trig", None)
    with pytest.raises(ZeeError, match="has no action 'wave'"):
        render.select_action(catalog, "wave", None)
    with pytest.raises(ZeeError, match="no 'trig' with elements"):
        render.select_action(catalog, "trig", ["tentacle"])
    assert render.main(["five_finger", "--action", "trig"]) == 2


def test_a_catalog_of_another_hand_is_refused() -> None:
    gripper = load_hand("bundled:parallel_gripper")
    foreign = extraction("bundled:five_finger").catalog.actions[0]
    with pytest.raises(ZeeError, match="not an actuated joint"):
        render.action_configuration(gripper, foreign)


def prefixed_tiny_hand(directory: Path, urdf: str = URDF) -> Path:
    """The tiny test hand as a .xacro whose every name (file names too) starts with the argument `prefix`."""
    prefixed = urdf.replace('name="', 'name="$(arg prefix)').replace('link="', 'link="$(arg prefix)').replace(
        'joint="', 'joint="$(arg prefix)')
    xacro = directory / "tiny.urdf.xacro"
    xacro.write_text(prefixed.replace('<robot name="$(arg prefix)tiny">', '<robot name="tiny" '
                                      'xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:arg name="prefix" '
                                      'default=""/>'))
    return xacro


def test_xacro_arguments_reach_the_drawn_hand(tmp_path: Path) -> None:
    """`zee render` takes the hand-description options every command that loads a hand takes (#12)."""
    xacro = prefixed_tiny_hand(tmp_path)
    out = tmp_path / "pinch.png"
    action = ["--action", "single_joint_multiple_tips_2", "--elements", "l_left_joint", "-o", str(out)]
    assert render.main([str(xacro), "--xacro-arg", "prefix:=l_", *action]) == 0
    assert decode(out.read_bytes()).shape[:2] == (render.SINGLE_PX[1], render.SINGLE_PX[0])
    assert render.main([str(xacro), *action]) == 2  # without the argument the joint is 'left_joint'


@pytest.mark.process
def test_the_viewer_draws_the_hand_its_xacro_arguments_give(tmp_path: Path) -> None:
    from zee import bus
    from zee.catalog.source import HandSource
    from zee.model.handinput import HandOptions
    from zee.viewer import Viewer

    xacro = prefixed_tiny_hand(tmp_path)
    with bus.open_session(bus.peer_config([bus.loopback(bus.free_port())])) as session:
        viewer = Viewer(session, [HandSource.parse(f"tiny={xacro}")], port=bus.free_port(),
                        options=HandOptions(xacro_args=("prefix:=l_",)))
        try:
            assert viewer.scenes["tiny"].model.actuated == ["l_left_joint"]
        finally:
            viewer.close()


# ------------------------------------------------------------------------------------------------ the camera


def any_hand(name: str) -> HandModel:
    return wild_model(name.removeprefix("wild:")) if name.startswith("wild:") else load_hand(name)


def frame_positions(hand: HandModel, q_act: np.ndarray, links: list[str]) -> list[np.ndarray]:
    """Link origins at a pose, from Pinocchio alone."""
    import pinocchio as pin

    data = hand.model.createData()
    pin.framesForwardKinematics(hand.model, data, hand.pin_configuration(hand.full_positions(q_act)))
    return [np.array(data.oMf[hand.model.getFrameId(link)].translation) for link in links]


def tip_positions(hand: HandModel, q_act: np.ndarray) -> dict[str, np.ndarray]:
    """Each finger's fingertip link origin."""
    return dict(zip([f.name for f in hand.fingers], frame_positions(hand, q_act, [f.fingertip for f in hand.fingers]),
                    strict=True))


def palm_slab_normal(hand: HandModel) -> np.ndarray:
    """The thinnest axis of the palm link's collision geometry (boxes and meshes) at the open pose, on the side
    the fingertips go when the hand closes: a reading of the palm that shares nothing with the renderer."""
    import pinocchio as pin

    data, gdata = hand.model.createData(), pin.GeometryData(hand.geom)
    pin.updateGeometryPlacements(hand.model, data, hand.geom, gdata,
                                 hand.pin_configuration(hand.full_positions(hand.open_q)))
    points = []
    for g, placement in zip(hand.geom.geometryObjects, gdata.oMg, strict=True):
        if hand.model.frames[g.parentFrame].name != hand.palm:
            continue
        if hasattr(g.geometry, "halfSide"):
            local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * g.geometry.halfSide
        else:
            local = np.asarray(g.geometry.vertices())
        points.append(local @ np.array(placement.rotation).T + np.array(placement.translation))
    stacked = np.concatenate(points)
    thin = np.linalg.eigh(np.cov((stacked - stacked.mean(axis=0)).T))[1][:, 0]
    opened, closed = tip_positions(hand, hand.open_q), tip_positions(hand, hand.closed_q)
    towards = np.mean([closed[f] - opened[f] for f in opened], axis=0)
    return thin if thin @ towards > 0 else -thin


@pytest.mark.parametrize("name", ["bundled:five_finger", "qbhand", "wild:allegro", "wild:shadow"])
def test_the_camera_looks_at_the_palm_with_the_fingertips_up(name: str) -> None:
    """Allegro was drawn side-on (its first finger joints spread, and the camera followed the closed pose)."""
    hand = any_hand(name)
    view = render.choose_view(hand, render.HandPoser(hand))
    normal = palm_slab_normal(hand)
    yaw, pitch = math.radians(render.YAW_DEG), math.radians(render.PITCH_DEG)
    angle = math.degrees(math.acos(float(view.back @ normal)))
    assert abs(angle - math.degrees(math.acos(math.cos(yaw) * math.cos(pitch)))) < 12, (name, angle)
    assert view.seen.startswith("viewed from the palm side")
    # Fingertips up, not rolled: the picture's horizontal is square to the way the fingers point (the palm link's
    # origin towards the median fingertip, square to the palm normal), which is up.
    palm = frame_positions(hand, hand.open_q, [hand.palm])[0]
    reach = np.median(list(tip_positions(hand, hand.open_q).values()), axis=0) - palm
    reach -= normal * float(reach @ normal)
    reach /= np.linalg.norm(reach)
    assert abs(float(view.right @ reach)) < math.sin(math.radians(12)), name
    assert float(view.up @ reach) > 0.8, name


@pytest.mark.parametrize(("name", "one_side", "other_side"), [
    ("bundled:parallel_gripper", ["left_jaw"], ["right_jaw"]),
    ("test_ee", ["finger_1"], ["finger_2", "finger_3"]),
    ("robotiq_3f", ["finger_middle"], ["finger_1", "finger_2"]),
    ("wild:robotiq_2f85", ["robotiq_85_left_finger_tip_link"], ["robotiq_85_right_finger_tip_link"]),
])
def test_a_gripper_closes_level_in_the_picture(name: str, one_side: list[str], other_side: list[str]) -> None:
    """Seen across its closing direction, jaws level: test_ee was drawn 40° tilted, robotiq_3f's fingers towards
    the camera."""
    hand = any_hand(name)
    view = render.choose_view(hand, render.HandPoser(hand))
    tips = tip_positions(hand, hand.open_q)
    line = np.mean([tips[f] for f in other_side], axis=0) - np.mean([tips[f] for f in one_side], axis=0)
    line /= np.linalg.norm(line)
    assert abs(float(view.back @ line)) < 0.3, name  # the jaws move in the picture's plane
    # Not rolled: up is from the palm towards the middle of the jaws, square to the line between them.
    middle = 0.5 * (np.mean([tips[f] for f in other_side], axis=0) + np.mean([tips[f] for f in one_side], axis=0))
    reach = middle - frame_positions(hand, hand.open_q, [hand.palm])[0]
    reach -= line * float(reach @ line)
    reach /= np.linalg.norm(reach)
    assert abs(float(view.right @ reach)) < math.sin(math.radians(3)), name
    assert float(view.up @ reach) > 0.9, name
    assert view.seen.startswith("viewed across the closing direction")


def test_only_the_hands_own_links_are_drawn() -> None:
    """Shadow's forearm and wrist and the Panda's arm carry collision geometry, and none of it is drawn."""
    for name, outside in (("shadow", {"rh_forearm", "rh_wrist"}), ("panda", {f"panda_link{i}" for i in range(8)})):
        hand = wild_model(name)
        poser = render.HandPoser(hand)
        links = [hand.model.frames[g.parentFrame].name for g in hand.geom.geometryObjects]
        assert outside <= set(links), name
        drawn = {link for link, mesh in zip(links, poser.meshes, strict=True) if mesh is not None}
        assert drawn and drawn <= hand.hand_links and not drawn & outside, name
        assert poser.skipped == [], name  # what is left out on purpose is no "unsupported shape"


# ------------------------------------------------------------------------------------- visual stand-ins

COVERED = URDF.replace("""<link name="palm"><collision>""", """<link name="palm">
    <visual><geometry><sphere radius="0.5"/></geometry></visual><collision>""").replace("</robot>", """
  <link name="cover">
    <visual><origin xyz="0 0 -0.035"/><geometry><mesh filename="cover.stl"/></geometry></visual>
    <visual><geometry><mesh filename="missing.stl"/></geometry></visual>
  </link>
  <link name="knob"><visual><geometry><cylinder radius="0.006" length="0.01"/></geometry></visual></link>
  <joint name="cover_joint" type="fixed"><parent link="palm"/><child link="cover"/></joint>
  <joint name="knob_joint" type="fixed"><parent link="left"/><child link="knob"/><origin xyz="-0.01 0 0.03"/></joint>
</robot>""")


def test_links_without_collision_geometry_are_drawn_from_their_visual_geometry(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "plain").mkdir()
    plain = HandModel(*write_hand(tmp_path / "plain"))
    (tmp_path / "cover.stl").write_text(box_stl((0.04, 0.02, 0.06)))
    urdf, srdf = write_hand(tmp_path, COVERED)
    hand = HandModel(urdf, srdf)
    poser = render.HandPoser(hand)
    assert poser.stand_ins.links == ["cover", "knob"]
    assert poser.links.count("palm") == 1  # a link with collision geometry is drawn from it alone
    assert len(poser.meshes) == len(poser.placements(hand.open_q)) == len(hand.geom.geometryObjects) + 2
    assert [s for s in poser.stand_ins.skipped if "missing.stl" in s and "not found" in s]
    # The cover hangs 6.5 cm below the palm, the knob moves with the left jaw: both in the picture.
    world = poser.world(hand.open_q)
    cover = world[poser.links.index("cover")]
    assert cover is not None and cover[:, 2].min() == pytest.approx(-0.065)
    closed = poser.world(hand.closed_q)[poser.links.index("knob")]
    assert closed is not None and not np.allclose(closed, world[poser.links.index("knob")])

    def drawn_height_over_width(h: HandModel) -> float:
        action = render.select_action(extract(h).catalog, "single_joint_multiple_tips_2", None)
        picture = decode(render.render_action(h, action))[100:]  # below the caption
        rows, columns = np.nonzero(np.abs(picture - 255).sum(axis=2) > 40)
        return float((rows.max() - rows.min()) / (columns.max() - columns.min()))

    # The cover makes the 5 cm hand 6 cm taller: the drawing is that much taller for its width.
    assert drawn_height_over_width(hand) > 1.4 * drawn_height_over_width(plain)
    assert render.main([str(urdf), str(srdf), "-o", str(tmp_path / "sheet.png")]) == 0
    said = capsys.readouterr().err
    assert "drawn from visual geometry (no collision geometry): cover, knob" in said
    assert "missing.stl" in said


def test_visual_stand_ins_are_read_with_the_hands_own_xacro_arguments(tmp_path: Path) -> None:
    from zee.model.handinput import HandOptions

    xacro = prefixed_tiny_hand(tmp_path, COVERED)
    (tmp_path / "l_cover.stl").write_text(box_stl((0.04, 0.02, 0.06)))
    options = HandOptions(xacro_args=("prefix:=l_",))
    hand = options.load(xacro, None)
    assert render.HandPoser(hand, options=options).stand_ins.links == ["l_cover", "l_knob"]
    # Read again without the argument, the file gives another text: nothing is drawn from it, and it is said.
    other = render.HandPoser(hand).stand_ins
    assert other.links == [] and "not the text the hand was loaded from" in other.skipped[0]
