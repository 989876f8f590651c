"""`zee render`: a picture of every action a hand can do, drawn offscreen on the CPU.

One tile per catalog action shows the hand's own links (below the palm: no arm, wrist or forearm) in that
action's pose (the open pose with the action's targets applied, mimic joints expanded by
`HandModel.full_positions`): their collision geometry, and for a link that has none its visual geometry (read
again from the URDF, which the hand model keeps no visual element of), with the tips of the involved fingers
highlighted, the links the action moves tinted, and, for pinches, the contact point and
normal. `--action NAME` draws one action as a single large image.

How it draws: every collision shape (boxes, spheres, cylinders, capsules, cones, ellipsoids, and the
triangle meshes pinocchio loaded into coal BVH models) becomes a triangle mesh in its geometry frame, once.
Meshes above their share of a per-hand triangle budget are decimated by vertex clustering (vertices snapped to
a grid whose cell grows until the mesh fits; faces that collapse are dropped), which is deterministic and keeps
the silhouette. For a pose, pinocchio places the geometries; the triangles are projected orthographically,
lit from the camera side (two-sided Lambert, since real meshes have inconsistent winding), sorted back to front
(painter's algorithm, stable sort) and filled as one matplotlib `PolyCollection` on the Agg canvas. There is
no GPU, display or random source involved, and the figure size, DPI and style are fixed, so the same input
gives the same PNG bytes.

The viewpoint comes from the hand itself, at its open pose. Each finger votes with the direction its tip starts
to move when every joint takes a small step towards closed, less the part along the finger's flexion axis (the
axis of its revolute joint nearest the tip, as `zee.model.roles` defines it), which is what a spread joint
adds. When the tips start towards each other (pairs of tips closing along the lines between them, on average at
least 0.4 as head-on as jaws) it is a gripper: the camera looks across its closing direction, so the jaws move in
the picture's plane, and up is from the palm towards the middle of the tips. Otherwise it is a hand whose tips
all start towards the palm side: the palm normal is the median of the votes, up is the median direction the
fingers point (each from its first joint to its tip, squared to the normal; a thumb held out sideways tilts
neither), and the camera looks at the palm, turned 35° about the up axis and raised 20° towards the fingertips,
so flexion (which starts along the palm normal) stays visible. Every tile of a sheet uses the same camera and
framing (the bounding box of the open pose and of every action's pose), so tiles compare at a glance. A single
action's image also shows, faintly behind, the open pose of the links the action moves.

Over the ~400-line guide on purpose: meshes, camera and painter are one pipeline for one picture, and `zee view`
and the tests use them together through this module (`zee.render.X`).
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import math
import sys
import textwrap
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from schemas.catalog import ActionCatalog, Contact, MultiPinchTight, PinchLoose, PinchTight
from zee.errors import ZeeError
from zee.exitcodes import run_command
from zee.model.handinput import HandOptions

# matplotlib, pinocchio and the hand model are imported where they are used: `zee --help` and every other
# subcommand import this module to list `render`, and should not pay for them.
if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.typing import RcKeyType

    from schemas.catalog import AnyAction
    from zee.model.hand import HandModel

DPI = 100
TILE_PX = (320, 340)  # one tile of a sheet: drawing plus a two-line caption
HEADER_PX = 70  # the sheet's title band
SINGLE_PX = (900, 980)  # --action
MAX_COLUMNS = 7
# Triangles drawn per pose (the heaviest corpus hand, HERI II, has 40k): a 300-pixel tile shows no more than
# 6k, a large single image more.
SHEET_BUDGET = 6_000
SINGLE_BUDGET = 24_000
MIN_MESH_FACES = 160  # no mesh is decimated below this, so small links keep their shape

# The camera. A tip's first motion is measured over this share of each joint's way from open to closed: small
# enough to be its direction at the open pose (a finger curling through all its joints bends the direction by
# about a tenth of a degree), large enough to be far above rounding (~0.1 mm on a real finger).
CLOSING_STEP = 0.002
MIN_TIP_MOTION = 1e-7  # metres: a tip that moves less does not vote
MIN_ACROSS = 0.1  # nor one whose motion is less than this share in its flexion plane (it only spreads)
CONVERGING = 0.4  # a gripper's tips start towards each other at least this head-on (see _convergence)
YAW_DEG, PITCH_DEG = 35.0, 20.0  # a hand's camera: turned from the palm normal about the approach axis, raised

# Colours (RGB 0..1): a neutral body, the links the action moves, the involved fingertips, contacts.
BODY = (0.66, 0.69, 0.74)
MOVED = (0.42, 0.60, 0.86)
TIP = (0.97, 0.55, 0.12)
CONTACT = (0.82, 0.08, 0.12)
GHOST = (0.86, 0.89, 0.94)  # the open pose behind a single action's picture
BACKGROUND = "#ffffff"
PANEL = "#f4f6f9"
INK = "#1d2430"
MUTED = "#5a6472"
AMBIENT, DIFFUSE = 0.38, 0.62

# Fixed style so a user's matplotlibrc cannot change the picture (or its bytes).
_STYLE: dict[RcKeyType, Any] = {
    "font.family": "DejaVu Sans",
    "savefig.facecolor": BACKGROUND,
    "figure.facecolor": BACKGROUND,
    "path.simplify": False,
    "agg.path.chunksize": 0,
}


# ================================================================================================ meshes


@dataclass(frozen=True)
class Mesh:
    """Triangles in a geometry's own frame."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64

    @property
    def size(self) -> int:
        return len(self.faces)


def _revolve(profile: Sequence[tuple[float, float]], segments: int) -> Mesh:
    """Surface of revolution about z of a (radius, z) profile; zero-radius points become poles."""
    angles = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    vertices: list[np.ndarray] = []
    rings: list[np.ndarray] = []  # vertex indices of each profile point (one index for a pole)
    for radius, z in profile:
        start = sum(len(v) for v in vertices)
        if radius <= 1e-12:
            vertices.append(np.array([[0.0, 0.0, z]]))
            rings.append(np.full(segments, start))
        else:
            vertices.append(np.column_stack([radius * ring, np.full(segments, z)]))
            rings.append(np.arange(start, start + segments))
    faces = []
    for a, b in itertools.pairwise(rings):
        a2, b2 = np.roll(a, -1), np.roll(b, -1)
        faces.append(np.column_stack([a, b, b2]))
        faces.append(np.column_stack([a, b2, a2]))
    f = np.concatenate(faces)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])  # pole fans have repeats
    return Mesh(np.concatenate(vertices), f[keep].astype(np.int64))


def _sphere_profile(
    radius: float, z0: float, z1: float, rings: int, upper: bool | None = None
) -> list[tuple[float, float]]:
    """Profile of a sphere (upper None), or of its upper/lower half shifted to z0/z1 (for capsules)."""
    if upper is None:
        thetas = np.linspace(0.0, math.pi, rings + 1)
        return [(radius * math.sin(t), radius * math.cos(t)) for t in thetas]
    thetas = np.linspace(0.0, math.pi / 2, rings // 2 + 1)
    if upper:
        return [(radius * math.sin(t), z1 + radius * math.cos(t)) for t in thetas]
    return [(radius * math.sin(t), z0 - radius * math.cos(t)) for t in thetas[::-1]]


def _box(half: np.ndarray) -> Mesh:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return Mesh(corners, np.array(faces, dtype=np.int64))


def shape_mesh(shape: Any) -> Mesh | None:
    """Triangles of a coal collision shape in its own frame; None for shapes zee cannot draw."""
    kind = type(shape).__name__
    if hasattr(shape, "num_tris") and hasattr(shape, "tri_indices"):  # BVHModel* (meshes)
        vertices = np.array(shape.vertices(), dtype=float).reshape(-1, 3)
        faces = np.array([[t[0], t[1], t[2]] for t in (shape.tri_indices(i) for i in range(shape.num_tris))],
                         dtype=np.int64).reshape(-1, 3)
        return Mesh(vertices, faces) if len(faces) else None
    if kind == "Box":
        return _box(np.array(shape.halfSide, dtype=float))
    if kind == "Sphere":
        return _revolve(_sphere_profile(shape.radius, 0, 0, 12), 20)
    if kind == "Ellipsoid":
        sphere = _revolve(_sphere_profile(1.0, 0, 0, 12), 20)
        return Mesh(sphere.vertices * np.array(shape.radii, dtype=float), sphere.faces)
    if kind == "Cylinder":
        r, h = shape.radius, shape.halfLength
        return _revolve([(0.0, h), (r, h), (r, -h), (0.0, -h)], 24)
    if kind == "Capsule":
        r, h = shape.radius, shape.halfLength
        return _revolve(_sphere_profile(r, -h, h, 12, True) + _sphere_profile(r, -h, h, 12, False), 20)
    if kind == "Cone":
        r, h = shape.radius, shape.halfLength
        return _revolve([(0.0, h), (r, -h), (0.0, -h)], 24)
    return None


def decimate(mesh: Mesh, max_faces: int) -> Mesh:
    """Vertex clustering: snap vertices to a grid, merge each cell's vertices at their mean, drop collapsed
    and duplicate faces; the cell grows by 25 % steps until the mesh has at most `max_faces` faces."""
    if mesh.size <= max_faces:
        return mesh
    lo = mesh.vertices.min(axis=0)
    extent = float(np.max(mesh.vertices.max(axis=0) - lo)) or 1.0
    cell = extent / math.sqrt(max_faces)  # a grid about as fine as the budget allows
    result = mesh
    for _ in range(60):
        keys = np.floor((mesh.vertices - lo) / cell).astype(np.int64)
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        count = np.bincount(inverse).astype(float)
        vertices = np.stack([np.bincount(inverse, mesh.vertices[:, k]) / count for k in range(3)], axis=1)
        faces = inverse[mesh.faces]
        faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
        _, unique = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
        faces = faces[np.sort(unique)]  # first occurrence of each face, in the original order
        result = Mesh(vertices, faces)
        if len(faces) <= max_faces:
            break
        cell *= 1.25
    return result


@dataclass(frozen=True)
class VisualStandIns:
    """Visual geometry drawn for the hand's links that have no collision geometry."""

    geom: Any  # pinocchio GeometryModel of those links' visual elements, placed like collision geometry
    links: list[str]  # the links drawn from it, in URDF order
    skipped: list[str]  # visual elements left out, each with its reason


def visual_stand_ins(hand: HandModel, options: HandOptions | None = None) -> VisualStandIns:
    """The visual geometry of the hand's links without collision geometry, which would otherwise vanish from
    the picture. The hand model keeps collision geometry only, so the URDF is read again (with the same
    packages and xacro arguments, `options`); when that no longer gives the text the hand was loaded from, or a
    visual mesh is missing, that geometry is left out and said so, as it only decorates."""
    import pinocchio as pin

    from zee.model import limits
    from zee.model.hand import find_mesh
    from zee.model.packages import PackageIndex
    from zee.model.urdferrors import captured_stderr
    from zee.model.xacrofile import expand, is_xacro, parse_xacro_args
    from zee.model.xmlfile import parse_xml, read_text

    frames = hand.model.frames
    bare = hand.hand_links - {frames[g.parentFrame].name for g in hand.geom.geometryObjects}
    empty = VisualStandIns(pin.GeometryModel(), [], [])
    if not bare:
        return empty
    options = options or HandOptions()
    packages = PackageIndex.from_env(options.package_paths)
    path = hand.urdf_path
    try:
        text = expand(path, parse_xacro_args(options.xacro_args), packages)[0] if is_xacro(path) else read_text(path)
    except ZeeError as exc:
        return VisualStandIns(empty.geom, [], [f"visual geometry: {exc}"])
    if hashlib.sha256(text.encode()).hexdigest() != hand.urdf_sha256:
        return VisualStandIns(empty.geom, [], [f"visual geometry: {path} is not the text the hand was loaded from"])
    doc = parse_xml(text, path, "robot")
    links, skipped = [], []
    for link in doc.root.findall("link"):
        name = link.get("name", "")
        for element in link.findall("collision") + ([] if name in bare else link.findall("visual")):
            link.remove(element)
        for visual in link.findall("visual"):
            if (mesh := visual.find("geometry/mesh")) is None:
                continue
            filename, where = mesh.get("filename", ""), f"link '{name}'"
            try:
                found = find_mesh(filename, path.resolve().parent, packages, path, doc.line(mesh), where)
                if found is not None:
                    limits.check_mesh(found, path, doc.line(mesh), where)
                    mesh.set("filename", str(found))
                    continue
                reason = "file not found"
            except ZeeError as exc:
                reason = str(exc)
            link.remove(visual)
            skipped.append(f"{where}: visual mesh '{filename}': {reason}")
        if link.findall("visual"):
            links.append(name)
    if not links:
        return VisualStandIns(empty.geom, [], skipped)
    try:
        with captured_stderr():
            geom = pin.buildGeomFromUrdfString(hand.model, ET.tostring(doc.root, encoding="unicode"),
                                               pin.GeometryType.VISUAL)
    except (ValueError, RuntimeError) as exc:
        return VisualStandIns(empty.geom, [], [*skipped, f"visual geometry of {', '.join(links)}: {exc}"])
    return VisualStandIns(geom, links, skipped)


def hand_meshes(hand: HandModel, face_budget: int = SHEET_BUDGET, extra: Sequence[Any] = ()) -> list[Mesh | None]:
    """Drawable mesh of every collision geometry of the hand's own links, then of every `extra` geometry object
    (visual stand-ins), None where the shape cannot be drawn and for an arm, wrist or forearm above the palm,
    with meshes above their share of `face_budget` decimated. Shared with the web viewer."""
    frames = hand.model.frames
    objects = [*hand.geom.geometryObjects, *extra]
    raw = [shape_mesh(g.geometry) if frames[g.parentFrame].name in hand.hand_links else None for g in objects]
    total = sum(m.size for m in raw if m is not None)
    if total <= face_budget:
        return raw
    # Primitives are cheap and exact: only meshes are decimated, each to its share of what remains.
    mesh_total = sum(m.size for m, g in zip(raw, objects, strict=True)
                     if m is not None and hasattr(g.geometry, "num_tris"))
    room = max(face_budget - (total - mesh_total), face_budget // 4)
    out: list[Mesh | None] = []
    for m, g in zip(raw, objects, strict=True):
        if m is not None and hasattr(g.geometry, "num_tris"):
            m = decimate(m, max(MIN_MESH_FACES, int(room * m.size / mesh_total)))
        out.append(m)
    return out


# ============================================================================================== posing


def action_configuration(hand: HandModel, action: AnyAction) -> np.ndarray:
    """Actuated positions of an action at 100 %: open pose, with the action's targets applied."""
    q = hand.open_q.copy()
    for joint, value in action.targets.items():
        if joint not in hand.joint or hand.joint[joint].kind != "actuated":
            raise ZeeError(f"action {action.name} {' '.join(action.elements)} sets '{joint}', which is not an "
                           f"actuated joint of {hand.name} (was the catalog extracted from another hand?)")
        q[hand.index(joint)] = value
    return q


class HandPoser:
    """Places the drawable meshes of a hand for a configuration (pinocchio forward kinematics): its collision
    geometry, then the visual stand-ins of links that have none (`options` are the hand's loading options)."""

    def __init__(self, hand: HandModel, face_budget: int = SHEET_BUDGET, options: HandOptions | None = None) -> None:
        import pinocchio as pin

        self.hand = hand
        self.stand_ins = visual_stand_ins(hand, options)
        objects = [*hand.geom.geometryObjects, *self.stand_ins.geom.geometryObjects]
        self.links = [hand.model.frames[g.parentFrame].name for g in objects]  # the link of every geometry
        self.meshes = hand_meshes(hand, face_budget, self.stand_ins.geom.geometryObjects)
        self._data = hand.model.createData()
        self._gdata = pin.GeometryData(hand.geom)
        self._vdata = pin.GeometryData(self.stand_ins.geom)
        self.skipped = sorted({type(g.geometry).__name__ for g, m, link in zip(objects, self.meshes, self.links,
                                                                              strict=True)
                               if m is None and link in hand.hand_links})
        # The palm's own geometry: what moves with the palm link (a wrist or arm above it may move it).
        palm_joint = hand.link_frame(hand.palm).parentJoint
        self.palm_geometries = [i for i, (g, m) in enumerate(zip(objects, self.meshes, strict=True))
                                if m is not None and g.parentJoint == palm_joint]

    def placements(self, q_act: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(rotation, translation) of every geometry in the hand's root frame."""
        return self.place(self.hand.full_positions(q_act))

    def place(self, full: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Same, from the positions of every non-fixed joint (order of `HandModel.joints`)."""
        import pinocchio as pin

        q = self.hand.pin_configuration(full)
        pin.updateGeometryPlacements(self.hand.model, self._data, self.hand.geom, self._gdata, q)
        pin.updateGeometryPlacements(self.hand.model, self._data, self.stand_ins.geom, self._vdata)  # same pose
        return [(np.array(m.rotation), np.array(m.translation)) for m in [*self._gdata.oMg, *self._vdata.oMg]]

    def world(self, q_act: np.ndarray) -> list[np.ndarray | None]:
        """World vertices of every drawable mesh (None where it has none)."""
        return [None if m is None else m.vertices @ r.T + p
                for m, (r, p) in zip(self.meshes, self.placements(q_act), strict=True)]


def _centroid(parts: Iterable[np.ndarray | None]) -> np.ndarray | None:
    """Centre of the bounding box of some vertex sets."""
    arrays = [v for v in parts if v is not None and len(v)]
    if not arrays:
        return None
    stacked = np.concatenate(arrays)
    return 0.5 * (stacked.min(axis=0) + stacked.max(axis=0))


# ============================================================================================== camera


@dataclass(frozen=True)
class View:
    """Orthographic camera: `right` and `up` span the picture, `back` points from the scene to the camera."""

    right: np.ndarray
    up: np.ndarray
    back: np.ndarray
    light: np.ndarray  # unit vector towards the light
    seen: str = "viewed from the hand's side"  # how, in words, for a picture's subtitle

    @classmethod
    def from_axes(cls, up: np.ndarray, back: np.ndarray, seen: str = "viewed from the hand's side") -> View:
        back = back / np.linalg.norm(back)
        up = up - back * float(up @ back)
        up = up / np.linalg.norm(up)
        right = np.cross(up, back)
        light = back + 0.45 * up - 0.35 * right  # over the viewer's left shoulder
        return cls(right, up, back, light / np.linalg.norm(light), seen)

    def project(self, points: np.ndarray) -> np.ndarray:
        return points @ np.stack([self.right, self.up], axis=1)


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else None


def _canonical(v: np.ndarray) -> np.ndarray:
    """`v` with its largest component positive: fixes the arbitrary sign of a principal axis."""
    return v if v[int(np.argmax(np.abs(v)))] >= 0 else -v


def _perpendicular(a: np.ndarray) -> np.ndarray:
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    v = _unit(np.cross(a, helper))
    assert v is not None
    return v


@dataclass(frozen=True)
class FingerFrame:
    """Where a finger starts on the palm and the axis it flexes about, at the open pose (root frame)."""

    base: np.ndarray  # origin of the finger's first joint
    flexion: np.ndarray | None  # axis of its revolute joint nearest the tip (`zee.model.roles`' rule)


def finger_frames(hand: HandModel) -> dict[str, FingerFrame]:
    """Every finger's base and flexion axis at the open pose; fingers of prismatic joints only flex along no axis."""
    from zee.model.roles import OpenAxes

    axes = OpenAxes(hand)
    frames: dict[str, FingerFrame] = {}
    for finger in hand.fingers:
        if not finger.chain:
            continue
        flexion = axes.flexion(finger)
        base = np.array(axes.data.oMi[hand.model.getJointId(finger.chain[0])].translation)
        frames[finger.name] = FingerFrame(base, None if flexion is None else flexion[1])
    return frames


@dataclass(frozen=True)
class HandAxes:
    """The hand's own directions at the open pose, in its root frame (unit vectors)."""

    approach: np.ndarray  # from the palm towards the fingertips, square to `normal` or `closing`: up in pictures
    normal: np.ndarray | None  # a hand's palm normal, on the side its fingers close towards
    closing: np.ndarray | None  # a gripper's closing direction (its tips close towards each other)


def hand_axes(hand: HandModel, poser: HandPoser) -> HandAxes | None:
    """The palm normal (or closing direction) and approach axis from the hand's own kinematics (see the module
    docstring); None for a hand without drawable geometry."""
    open_world = poser.world(hand.open_q)
    whole = _centroid(open_world)
    if whole is None:
        return None
    palm = _centroid(open_world[i] for i in poser.palm_geometries)
    palm = whole if palm is None else palm
    everything = np.concatenate([v for v in open_world if v is not None])
    longest = _canonical(np.linalg.svd(everything - everything.mean(axis=0), full_matrices=False)[2][0])
    # How each tip starts to move when the hand closes: a small step of every joint from open towards closed,
    # less the part along the finger's flexion axis (a spread joint swings the tip along it: not the palm's side).
    started = poser.world(hand.open_q + CLOSING_STEP * (hand.closed_q - hand.open_q))
    frames = finger_frames(hand)
    tips, pointing, starts, voters = [], [], [], []
    for finger in hand.fingers:
        o = _centroid(open_world[i] for i in finger.geometries)
        s = _centroid(started[i] for i in finger.geometries)
        frame = frames.get(finger.name)
        if o is None or s is None or frame is None:
            continue
        tips.append(o)
        if (along := _unit(o - frame.base)) is not None:
            pointing.append(along)
        moved = s - o
        d = moved if frame.flexion is None else moved - frame.flexion * float(moved @ frame.flexion)
        if float(np.linalg.norm(d)) > max(MIN_TIP_MOTION, MIN_ACROSS * float(np.linalg.norm(moved))):
            starts.append(d / np.linalg.norm(d))
            voters.append(o)
    # The reach: from the palm towards the middle of the tips (their bounding box's centre, which a gripper's
    # symmetry keeps on its axis).
    reach = _unit(_centroid([np.array(tips)]) - palm) if tips else None
    reach = longest if reach is None else reach
    if not starts:
        return HandAxes(reach, None, None)
    u = np.array(starts)
    if abs(_convergence(np.array(voters), u)) < CONVERGING:
        # A hand: the tips start the same way, along the palm normal. Their median, and the median of where the
        # fingers point (base to tip) for up: a thumb sweeping across the palm or held out sideways tilts neither.
        normal = _unit(np.median(u, axis=0))
        if normal is None:
            normal = _canonical(np.linalg.eigh(u.T @ u)[1][:, -1])
        fingers = np.median(pointing, axis=0) if pointing else reach
        return HandAxes(_square(fingers, normal, reach), normal, None)
    # A gripper: the tips close towards each other. What they share (rising over the palm as they close) removed,
    # the main axis of the rest (its second moment's main eigenvector) is the closing direction.
    rest = u - u.mean(axis=0)
    closing = _canonical(np.linalg.eigh(rest.T @ rest)[1][:, -1])
    return HandAxes(_square(reach, closing, longest), None, closing)


def _convergence(tips: np.ndarray, starts: np.ndarray) -> float:
    """How head-on the tips start towards each other, over all pairs: 1 when every pair closes along the line
    between them (a gripper), -1 when they part so (a gripper whose open pose is closed), 0 when they move alike
    (a hand's fingers curling together) or alone."""
    rates = []
    for i, j in itertools.combinations(range(len(tips)), 2):
        line = _unit(tips[i] - tips[j])
        if line is not None:
            rates.append(-0.5 * float(line @ (starts[i] - starts[j])))
    return float(np.mean(rates)) if rates else 0.0


def _square(direction: np.ndarray, axis: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """`direction` without its part along `axis` (unit); `fallback` the same way when little is left."""
    for d in (direction, fallback):
        rest = d - axis * float(d @ axis)
        if float(np.linalg.norm(rest)) > 0.2 * float(np.linalg.norm(d)):
            return rest / np.linalg.norm(rest)
    return _perpendicular(axis)


def choose_view(hand: HandModel, poser: HandPoser) -> View:
    """A readable camera from the hand's own geometry (see the module docstring)."""
    axes = hand_axes(hand, poser)
    if axes is None:
        return View.from_axes(np.array([0.0, 0.0, 1.0]), np.array([1.0, -1.0, 0.5]))
    up = axes.approach
    pitch = math.radians(PITCH_DEG)
    if axes.normal is not None:
        # A hand: look at the palm, turned about the approach axis and raised towards the fingertips, so that
        # flexion (which starts along the palm normal) is not hidden.
        side = np.cross(up, axes.normal)
        yaw = math.radians(YAW_DEG)
        back = math.cos(pitch) * (math.cos(yaw) * axes.normal + math.sin(yaw) * side) + math.sin(pitch) * up
        return View.from_axes(up, back, "viewed from the palm side, fingertips up")
    if axes.closing is not None:
        # A gripper: look across the closing direction, so the jaws move in the picture's plane.
        across = np.cross(up, axes.closing)
        back = math.cos(pitch) * across + math.sin(pitch) * up + 0.25 * axes.closing
        return View.from_axes(up, back, "viewed across the closing direction, fingertips up")
    return View.from_axes(up, _perpendicular(up) + 0.3 * up, "fingertips up")


# ============================================================================================= drawing


@dataclass
class Frame:
    """The picture area in camera units, shared by every tile of a sheet."""

    x0: float
    x1: float
    y0: float
    y1: float

    @classmethod
    def around(cls, view: View, poses: Iterable[list[np.ndarray | None]], aspect: float, margin: float = 0.07) -> Frame:
        """Smallest frame of the given width/height `aspect` holding every pose, with a margin."""
        pts = np.concatenate([view.project(v) for pose in poses for v in pose if v is not None])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre, span = 0.5 * (lo + hi), np.maximum(hi - lo, 1e-6) * (1 + 2 * margin)
        width, height = max(span[0], span[1] * aspect), max(span[1], span[0] / aspect)
        return cls(centre[0] - width / 2, centre[0] + width / 2, centre[1] - height / 2, centre[1] + height / 2)

    @property
    def size(self) -> float:
        return max(self.x1 - self.x0, self.y1 - self.y0)


def involved_fingers(hand: HandModel, action: AnyAction) -> list[str]:
    fingers = [e for e in action.elements if e in hand.finger]
    fingers += [f for f in getattr(action, "fingers", []) if f in hand.finger and f not in fingers]
    return fingers


def contacts_of(action: AnyAction) -> list[Contact]:
    if isinstance(action, PinchTight):
        return [action.contact]
    if isinstance(action, PinchLoose):
        return [action.closest]
    if isinstance(action, MultiPinchTight):
        return list(action.contacts)
    return []


def kind_of(action: AnyAction) -> str:
    return str(type(action).__struct_config__.tag)


def caption(hand: HandModel, action: AnyAction) -> tuple[str, str]:
    """(title, detail) under a tile: the action (and its kind when the name differs) and its elements."""
    kind = kind_of(action)
    title = action.name if action.name.startswith(kind) else f"{action.name} ({kind})"
    detail = " + ".join(action.elements)
    fingers = getattr(action, "fingers", None)
    if fingers:  # single_joint_multiple_tips: the element is a joint; say which tips it moves
        detail += f" → {', '.join(fingers)}"
    return title, detail


class Painter:
    """Draws poses of one hand from one view."""

    def __init__(self, hand: HandModel, face_budget: int = SHEET_BUDGET, options: HandOptions | None = None) -> None:
        self.hand = hand
        self.poser = HandPoser(hand, face_budget, options)
        self.view = choose_view(hand, self.poser)
        self.open_world = self.poser.world(hand.open_q)
        self._tips = {f.name: set(f.geometries) for f in hand.fingers}

    def colours(self, world: list[np.ndarray | None], fingers: Sequence[str]) -> list[tuple[float, float, float]]:
        tips = set().union(*(self._tips[f] for f in fingers)) if fingers else set()
        out = []
        for i, (v, v0) in enumerate(zip(world, self.open_world, strict=True)):
            if i in tips:
                out.append(TIP)
            elif v is not None and v0 is not None and not np.allclose(v, v0, atol=1e-7):
                out.append(MOVED)
            else:
                out.append(BODY)
        return out

    def draw_ghost(self, ax: Axes, world: list[np.ndarray | None]) -> None:
        """The open pose of the links that `world` moves, flat and faint, behind everything else."""
        from matplotlib.collections import PolyCollection

        tris = [v0[m.faces] for v, v0, m in zip(world, self.open_world, self.poser.meshes, strict=True)
                if v is not None and v0 is not None and m is not None and not np.allclose(v, v0, atol=1e-7)]
        if tris:
            t = np.concatenate(tris)
            order = np.argsort((t @ self.view.back).mean(axis=1), kind="stable")
            xy = self.view.project(t.reshape(-1, 3)).reshape(-1, 3, 2)[order]
            ghost = PolyCollection(xy, facecolors=GHOST, edgecolors=GHOST,  # type: ignore[arg-type]  # see below
                                   linewidths=0.3, zorder=0.5)
            ax.add_collection(ghost, autolim=False)

    def draw(self, ax: Axes, world: list[np.ndarray | None], colours: list[tuple[float, float, float]],
             frame: Frame, contacts: Sequence[Contact] = (), linewidth: float = 0.3) -> None:
        from matplotlib.collections import PolyCollection

        tris, rgb = [], []
        for v, mesh, colour in zip(world, self.poser.meshes, colours, strict=True):
            if v is None or mesh is None:
                continue
            tris.append(v[mesh.faces])
            rgb.append(np.broadcast_to(np.array(colour), (mesh.size, 3)))
        ax.set_xlim(frame.x0, frame.x1)
        ax.set_ylim(frame.y0, frame.y1)
        ax.set_axis_off()
        if tris:
            t = np.concatenate(tris)  # (k, 3 vertices, 3)
            base = np.concatenate(rgb)
            normals = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            length = np.linalg.norm(normals, axis=1)
            keep = length > 1e-18  # zero-area triangles draw nothing and have no normal
            t, base, normals, length = t[keep], base[keep], normals[keep], length[keep]
            # Two-sided Lambert: mesh winding is unreliable in real descriptions.
            shade = AMBIENT + DIFFUSE * np.abs(normals @ self.view.light) / length
            faces = np.clip(base * shade[:, None], 0.0, 1.0)
            depth = (t @ self.view.back).mean(axis=1)
            order = np.argsort(depth, kind="stable")  # far to near; ties keep geometry order
            xy = self.view.project(t.reshape(-1, 3)).reshape(-1, 3, 2)[order]
            colors = faces[order]
            # An (n, 3, 2) array takes matplotlib's fast path (path codes built once; its stub wants a Sequence);
            # autolim off because the limits are the shared frame.
            polys = PolyCollection(xy, facecolors=colors, edgecolors=colors,  # type: ignore[arg-type]
                                   linewidths=linewidth, antialiaseds=True)
            ax.add_collection(polys, autolim=False)
        arrow = 0.16 * frame.size
        for c in contacts:
            p = self.view.project(np.array(c.point))
            n = self.view.project(np.array(c.normal))
            ax.annotate("", xy=(p[0] + arrow * n[0], p[1] + arrow * n[1]), xytext=(p[0], p[1]),
                        arrowprops={"arrowstyle": "-|>", "color": CONTACT, "lw": 1.6, "shrinkA": 0, "shrinkB": 0,
                                    "mutation_scale": 11}, zorder=5)
            ax.plot([p[0]], [p[1]], marker="o", markersize=5.5, color=CONTACT, markeredgecolor="white",
                    markeredgewidth=0.9, zorder=6)


def _figure(width_px: int, height_px: int) -> Figure:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI, facecolor=BACKGROUND)
    return fig


def _png(fig: Figure) -> bytes:
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    # No "Software" entry: the bytes then depend on the picture only, not on the matplotlib version string.
    fig.savefig(buffer, format="png", dpi=DPI, metadata={"Software": None})
    return buffer.getvalue()


@contextmanager
def _styled() -> Iterator[None]:
    """Matplotlib's built-in defaults plus zee's style, whatever the user's matplotlibrc says."""
    import matplotlib

    with matplotlib.rc_context():
        matplotlib.rcdefaults()
        matplotlib.rcParams.update(_STYLE)
        yield


def _shorten(text: str, width: int) -> str:
    return textwrap.shorten(text, width=width, placeholder=" …") if len(text) > width else text


def _legend(fig: Figure, x_px: float, y_px: float, size: float, ghost: bool = False) -> None:
    """A one-line colour legend starting at (x_px, y_px) from the figure's top left; `ghost`: the picture
    also shows the open pose as a pale silhouette."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    renderer = FigureCanvasAgg(fig).get_renderer()
    width, height = fig.get_figwidth() * DPI, fig.get_figheight() * DPI
    items = [("fingertips of the action", TIP), ("links it moves", MOVED), ("contact point and normal", CONTACT)]
    if ghost:
        items.append(("pale: where those links are at the open pose", GHOST))
    for label, colour in items:
        for text, colour_, fontsize in (("■", colour, size + 3), (label, MUTED, size)):
            artist = fig.text(x_px / width, 1 - y_px / height, text, va="baseline", color=colour_, fontsize=fontsize)
            x_px += artist.get_window_extent(renderer).width + 4
        x_px += 14


TILE_CAPTION_PX, TILE_PAD_PX = 44, 6


def sheet_layout(count: int) -> tuple[int, int]:
    """(columns, rows) of a sheet of `count` tiles."""
    columns = max(1, min(count, MAX_COLUMNS, math.ceil(math.sqrt(count))))
    return columns, max(1, math.ceil(count / columns))


def sheet_size(count: int) -> tuple[int, int]:
    """Pixel (width, height) of a sheet of `count` actions."""
    columns, rows = sheet_layout(count)
    return max(columns * TILE_PX[0], 2 * TILE_PX[0]), HEADER_PX + rows * TILE_PX[1]


def tile_boxes(count: int) -> list[tuple[int, int, int, int]]:
    """Drawing area (left, top, right, bottom), in pixels from the sheet's top left, of each of `count` tiles."""
    columns, _ = sheet_layout(count)
    tw, th = TILE_PX
    boxes = []
    for i in range(count):
        left, top = (i % columns) * tw + TILE_PAD_PX, HEADER_PX + (i // columns) * th + TILE_PAD_PX
        boxes.append((left, top, left + tw - 2 * TILE_PAD_PX, top + th - TILE_CAPTION_PX - 2 * TILE_PAD_PX))
    return boxes


def render_sheet(hand: HandModel, catalog: ActionCatalog, painter: Painter | None = None) -> bytes:
    """PNG bytes of one tile per catalog action, in catalog order, left to right and top to bottom."""
    painter = painter or Painter(hand)
    actions = list(catalog.actions)
    if not actions:
        raise ZeeError(f"the catalog of {catalog.hand} has no actions to draw")
    width, height = sheet_size(len(actions))
    tw, th = TILE_PX
    boxes = tile_boxes(len(actions))
    worlds = [painter.poser.world(action_configuration(hand, a)) for a in actions]
    draw_w, draw_h = boxes[0][2] - boxes[0][0], boxes[0][3] - boxes[0][1]
    frame = Frame.around(painter.view, [painter.open_world, *worlds], draw_w / draw_h)
    with _styled():
        from matplotlib.patches import Rectangle

        fig = _figure(width, height)
        fig.text(12 / width, 1 - 26 / height, f"{hand.name}: {len(actions)} actions", fontsize=15,
                 fontweight="bold", color=INK, va="baseline")
        fig.text(12 / width, 1 - 48 / height,
                 f"{hand.urdf_path.name} · catalog {catalog.hand} · {painter.view.seen}",
                 fontsize=8.5, color=MUTED, va="baseline")
        _legend(fig, 12, 64, 8.0)
        for action, world, (left, top, _, bottom) in zip(actions, worlds, boxes, strict=True):
            x0, y0 = left - TILE_PAD_PX, top - TILE_PAD_PX  # the tile's corner
            fig.patches.append(Rectangle(((x0 + 3) / width, 1 - (y0 + th - 3) / height), (tw - 6) / width,
                                         (th - 6) / height, transform=fig.transFigure, facecolor=PANEL,
                                         edgecolor="#dde2e8", linewidth=0.8, zorder=-1))
            ax = fig.add_axes((left / width, 1 - bottom / height, draw_w / width, draw_h / height))
            painter.draw(ax, world, painter.colours(world, involved_fingers(hand, action)), frame,
                         contacts_of(action))
            title, detail = caption(hand, action)
            baseline = y0 + th - TILE_CAPTION_PX
            fig.text((x0 + tw / 2) / width, 1 - (baseline + 14) / height, _shorten(title, 44),
                     ha="center", fontsize=9.5, fontweight="bold", color=INK, va="baseline")
            fig.text((x0 + tw / 2) / width, 1 - (baseline + 31) / height, _shorten(detail, 54),
                     ha="center", fontsize=8, color=MUTED, va="baseline")
        return _png(fig)


def render_action(hand: HandModel, action: AnyAction, painter: Painter | None = None) -> bytes:
    """PNG bytes of one action, large, with the open pose of the links it moves faintly behind."""
    painter = painter or Painter(hand, SINGLE_BUDGET)
    width, height = SINGLE_PX
    caption_px, pad = 96, 16
    world = painter.poser.world(action_configuration(hand, action))
    draw_w, draw_h = width - 2 * pad, height - caption_px - 2 * pad
    frame = Frame.around(painter.view, [painter.open_world, world], draw_w / draw_h, margin=0.05)
    with _styled():
        fig = _figure(width, height)
        ax = fig.add_axes((pad / width, pad / height, draw_w / width, draw_h / height))
        painter.draw_ghost(ax, world)
        painter.draw(ax, world, painter.colours(world, involved_fingers(hand, action)), frame, contacts_of(action),
                     linewidth=0.4)
        title, detail = caption(hand, action)
        fig.text(20 / width, 1 - 36 / height, f"{hand.name}: {title}", fontsize=18, fontweight="bold", color=INK,
                 va="baseline")
        targets = ", ".join(f"{j} {v:+.3f}" for j, v in action.targets.items())
        fig.text(20 / width, 1 - 60 / height, _shorten(f"{detail} · targets {targets}", 110), fontsize=9.5,
                 color=MUTED, va="baseline")
        _legend(fig, 20, 82, 9.0, ghost=True)
        return _png(fig)


def select_action(catalog: ActionCatalog, name: str, elements: Sequence[str] | None) -> AnyAction:
    """The catalog action named `name` (with these elements, in any order, when given)."""
    matches = [a for a in catalog.actions if a.name == name]
    if not matches:
        names = ", ".join(dict.fromkeys(a.name for a in catalog.actions))
        raise ZeeError(f"{catalog.hand} has no action '{name}'; it has: {names}")
    if elements:
        wanted = sorted(elements)
        matches = [a for a in matches if sorted(a.elements) == wanted]
        if not matches:
            raise ZeeError(f"{catalog.hand} has no '{name}' with elements {' '.join(elements)}")
    if len(matches) > 1:
        options = "; ".join(" ".join(a.elements) for a in matches)
        raise ZeeError(f"'{name}' has {len(matches)} variants ({options}): choose one with --elements")
    return matches[0]


# ================================================================================================ CLI


def _load_catalog(hand: HandModel, path: str | None) -> ActionCatalog:
    if path is None:
        from zee.extraction.extract import extract

        return extract(hand).catalog
    from zee.catalog.files import read_catalog

    catalog = read_catalog(Path(path))
    if (catalog.urdf_sha256, catalog.srdf_sha256) != (hand.urdf_sha256, hand.srdf_sha256):
        print(f"zee render: warning: {path} was extracted from other URDF/SRDF files than these", file=sys.stderr)
    return catalog


def cmd_render(args: argparse.Namespace) -> int:
    import time

    from zee.catalog.source import resolve_hand

    if args.sim:  # the physics scene through MuJoCo's offscreen renderer
        from zee.physics.picture import render_scene

        return render_scene(args.urdf, args.srdf, args.sim, args.output)
    urdf, srdf = resolve_hand(args.urdf, args.srdf)
    start = time.perf_counter()
    options = HandOptions.from_args(args)
    hand = options.load(urdf, srdf, open_state=args.open_state)
    catalog = _load_catalog(hand, args.catalog)
    if args.action:
        action = select_action(catalog, args.action, args.elements)
        painter = Painter(hand, SINGLE_BUDGET, options)
        png = render_action(hand, action, painter)
        default = f"{hand.name}.{'_'.join([action.name, *action.elements])}.png"
    else:
        if args.elements:
            raise ZeeError("--elements needs --action")
        painter = Painter(hand, SHEET_BUDGET, options)
        png = render_sheet(hand, catalog, painter)
        default = f"{hand.name}.actions.png"
    output = Path(args.output or default)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_bytes(png)
    if painter.poser.skipped:
        print(f"zee render: not drawn (unsupported shapes): {', '.join(painter.poser.skipped)}", file=sys.stderr)
    stand_ins = painter.poser.stand_ins
    if stand_ins.links:
        print(f"zee render: drawn from visual geometry (no collision geometry): {', '.join(stand_ins.links)}",
              file=sys.stderr)
    for reason in stand_ins.skipped:
        print(f"zee render: not drawn: {reason}", file=sys.stderr)
    print(f"wrote {output} ({time.perf_counter() - start:.2f} s)", file=sys.stderr)
    return 0


def add_commands(subparsers: Any) -> None:
    """Add `zee render` to the CLI's subparsers."""
    p = subparsers.add_parser(
        "render", help="draw every action of a hand into a PNG contact sheet",
        description="Draw the hand in the pose of each action of its catalog (one tile per action, fingertips "
        "of the action highlighted, contact point and normal of pinches), offscreen, into a PNG. Without "
        "--catalog the actions are extracted first. The same input gives the same bytes.",
    )
    p.add_argument("urdf", nargs="?", help="URDF (or .xacro) file, or a bundled hand name (default five_finger)")
    p.add_argument("srdf", nargs="?", help="SRDF file")
    p.add_argument("--catalog", metavar="FILE", help="catalog file (.yaml or .json) from `zee extract -o`")
    p.add_argument("-o", "--output", metavar="PNG", help="output file (default <hand>.actions.png, or "
                   "<hand>.<action>_<elements>.png with --action)")
    p.add_argument("--action", metavar="NAME", help="draw only this action, as a single large image")
    p.add_argument("--elements", nargs="*", metavar="E", help="the action's fingers (or joint), when it has several")
    p.add_argument("--open-state", default="open", metavar="NAME", help="SRDF group_state used as the open pose")
    p.add_argument("--sim", metavar="SCENE", help="instead: a picture of this hal_mujoco scene (file or shipped "
                   "name; the hand is the scene's unless given) through MuJoCo's offscreen renderer")
    HandOptions.add_arguments(p)
    p.set_defaults(run=cmd_render)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zee")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["render", *(sys.argv[1:] if argv is None else argv)])
    return run_command(lambda: args.run(args), "zee render")


if __name__ == "__main__":
    sys.exit(main())
