"""The hand model (DESIGN §2): what zee knows about a hand from its URDF + SRDF.

Pinocchio is loaded with `mimic=False` (its own mimic support fails on leader-after-follower joint order
and on chains of mimics), and zee applies the couplings itself: every non-fixed joint value is a function
of the actuated joints, `full = couple(q_actuated)`.

Over the ~400-line guide on purpose: one class, whose construction is one pass over the files (joints,
couplings, fingers, meshes, collision pairs) with every step reading what the one before built; the parts it
reads with (XML, SRDF, tree inference, xacro, packages, expressions, limits) are the other `zee.model` modules.
"""

from __future__ import annotations

import hashlib
import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path
from typing import cast

import coal
import numpy as np
import pinocchio as pin

from schemas.catalog import DEFAULT_CONTACT_TOLERANCE as TOUCHING  # tips this close touch
from schemas.hand import (
    DEFAULT_EFFORT,
    DEFAULT_VELOCITY,
    FingerInfo,
    HandInfo,
    JointInfo,
    JointKind,
    JointType,
    MimicInfo,
)
from zee.errors import (
    BadExpression,
    DegenerateMesh,
    HandDescriptionError,
    MimicCycle,
    MissingMesh,
    NoActuatedJoint,
    UnknownReference,
)
from zee.model import limits
from zee.model.expr import ExpressionError, Fn, compile_expression, evaluate
from zee.model.kintree import ChainSpec, KinTree, NotAHand
from zee.model.packages import PackageIndex
from zee.model.srdf import HandChoice, Srdf
from zee.model.srdfwriter import write_srdf
from zee.model.urdferrors import captured_stderr, check_single_parents, explain
from zee.model.xacrofile import BadXacroArgument, check_declared, expand, is_xacro
from zee.model.xmlfile import XmlDocument, parse_xml, read_text

MOVING_TYPES = ("revolute", "prismatic", "continuous")
log = logging.getLogger("zee.model")


@dataclass(frozen=True)
class MimicStep:
    """One `<mimic>` tag: `follower = multiplier·leader + offset`, or `expression(leader)` clamped."""

    multiplier: float = 1.0
    offset: float = 0.0
    expression: str | None = None
    function: Fn | None = None
    clamp: tuple[float, float] | None = None

    def apply(self, x: float, clamp: bool = True) -> float:
        if self.function is None:
            return self.multiplier * x + self.offset
        value = evaluate(self.function, x)
        if clamp and self.clamp is not None:
            value = min(max(value, self.clamp[0]), self.clamp[1])
        return value


@dataclass(frozen=True)
class Coupling:
    """A mimic joint's position as a function of its (flattened) actuated leader."""

    leader: str
    steps: tuple[MimicStep, ...]

    @property
    def linear(self) -> tuple[float, float] | None:
        """(multiplier, offset) of the whole chain when it is linear, else None."""
        k, o = 1.0, 0.0
        for step in self.steps:
            if step.function is not None:
                return None
            k, o = step.multiplier * k, step.multiplier * o + step.offset
        return k, o

    def value(self, x: float, clamp: bool = True) -> float:
        for step in self.steps:
            x = step.apply(x, clamp)
        return x

    def derivative(self, x: float, clamp: bool = True) -> float:
        if (lin := self.linear) is not None:
            return lin[0]
        h = 1e-6
        return (self.value(x + h, clamp) - self.value(x - h, clamp)) / (2 * h)


@dataclass(frozen=True)
class Joint:
    name: str
    type: JointType
    kind: JointKind  # outside: upstream of the palm (arm, wrist, base), held open
    lower: float
    upper: float
    velocity: float
    effort: float
    parent_link: str
    child_link: str
    open: float = 0.0
    coupling: Coupling | None = None
    tie_upper: bool = False  # limits symmetric about open: the hand's geometry says it closes upwards

    @property
    def closed(self) -> float:
        """The limit farther from the open value (ties go to the lower limit, unless `tie_upper`)."""
        if self.upper - self.open == self.open - self.lower:
            return self.upper if self.tie_upper else self.lower
        return self.upper if self.upper - self.open > self.open - self.lower else self.lower


@dataclass(frozen=True)
class Finger:
    name: str
    base_link: str
    tip_link: str
    fingertip: str  # last link of the chain with collision geometry
    chain: tuple[str, ...]  # non-fixed joints from base to tip
    geometries: tuple[int, ...]  # collision geometry indices of the fingertip


class HandModel:
    """Kinematics, joints, fingers and collision geometry of one hand.

    `srdf` may be None: the fingers are then inferred from the URDF's tree (`zee.model.kintree`), and `srdf_text` is
    the SRDF zee would write for them (its SHA-256 is the catalog's `srdf_sha256`). `.xacro` files are expanded
    with `xacro_args` and the files' defaults; `package://` and `$(find ...)` resolve through `packages`.
    Only joints below the palm belong to the hand: every other moving joint is of kind `outside`, held at its
    open value, and never actuated.
    """

    def __init__(
        self, urdf: str | Path, srdf: str | Path | None = None, open_state: str = "open", *,
        packages: PackageIndex | None = None, xacro_args: dict[str, str] | None = None,
        end_effector: str | None = None, palm: str | None = None,
    ) -> None:
        self.urdf_path = Path(urdf)
        self.srdf_path = Path(srdf) if srdf is not None else None
        packages = packages if packages is not None else PackageIndex.from_env()
        urdf_text, srdf_text = self._read_files(packages, xacro_args or {})
        self.urdf_sha256 = hashlib.sha256(urdf_text.encode()).hexdigest()
        udoc = _parsed(urdf_text, self.urdf_path)
        limits.check_counts(udoc)  # before Pinocchio, whose memory grows with the cube of the joint count
        check_single_parents(udoc)
        if udoc.root.find("link") is None:  # Pinocchio would say "No name given for the robot" or "No link elements"
            what = "a file of xacro macros that nothing calls? Give the file that calls them" if \
                self.urdf_path.name.endswith(".xacro") else "give a robot description"
            raise HandDescriptionError(f"no <link> in it ({what})", self.urdf_path)
        self.name = udoc.root.get("name", self.urdf_path.stem)

        urdf_joints = _urdf_joints(udoc)
        self.tree = KinTree.from_urdf(udoc.root)
        self.link_parent = self.tree.parent  # child -> (joint, parent)
        self.links = set(self.tree.links)
        self._resolve_meshes(udoc, packages)
        srdf_model: Srdf | None = None
        if srdf_text is not None and self.srdf_path is not None:  # read only when given
            sdoc = _parsed(srdf_text, self.srdf_path)
            srdf_model = Srdf(sdoc, self.links, {name: child for name, (_, child) in self.tree.joints.items()})
        elif end_effector is not None:
            raise HandDescriptionError(f"--end-effector {end_effector}: there is no SRDF to choose from",
                                       self.urdf_path)
        if palm is not None and srdf_model is not None:
            raise HandDescriptionError(f"--palm {palm}: the SRDF names the hand (choose among its end effectors "
                                       "with --end-effector)", self.srdf_path)
        if palm is not None and palm not in self.links:
            raise HandDescriptionError(f"--palm {palm}: no such link in the URDF", self.urdf_path)
        open_state = self._open_state(srdf_model, open_state)

        xml = ET.tostring(udoc.root, encoding="unicode")
        self.urdf_xml = xml  # expanded, meshes resolved: what Pinocchio loaded (an independent check reloads it)
        failure: Exception | None = None
        with captured_stderr() as urdfdom_said:
            try:
                self.model = pin.buildModelFromXML(xml)
                self.geom = pin.buildGeomFromUrdfString(self.model, xml, pin.GeometryType.COLLISION)
            except (ValueError, RuntimeError) as exc:
                failure, urdfdom_said.pass_on = exc, False
        if failure is not None:
            raise explain(failure, udoc, urdfdom_said.text) from None
        self._check_mesh_volumes()
        self.data = self.model.createData()

        # The hand inside the description: after Pinocchio, so that a malformed tree is reported as urdfdom sees it.
        if srdf_model is not None:
            self.choice = srdf_model.choose(self.tree, end_effector)
        else:
            try:
                inference = self.tree.infer(palm)
            except HandDescriptionError as exc:  # not a hand, several hands: of this URDF
                exc.file = exc.file or str(self.urdf_path)
                raise
            how = f"chosen with --palm {palm}: " if palm is not None else ""
            self.choice = HandChoice(inference.fingers, None, None, inference.palm,
                                     f"no SRDF: {how}palm '{inference.palm}' inferred from the URDF tree",
                                     inference.dropped, inference.bars)
        self.palm = self.choice.palm or self.tree.common_ancestor([f.base for f in self.choice.fingers])
        self.outside = self._outside_joints()
        self.hand_links = set(self.tree.subtree(self.palm))

        self.joints = self._build_joints(udoc, urdf_joints, srdf_model, open_state)
        self.joint = {j.name: j for j in self.joints}
        self.actuated = [j.name for j in self.joints if j.kind == "actuated"]
        if not self.actuated:
            held = [j.name for j in self.joints if j.kind == "passive"]
            why = (f"; held: {', '.join(held)} (an SRDF passive_joint, equal limits, no geometry moved or left out of "
                   "the end effector's group: the warnings say which)") if held else ""
            raise NoActuatedJoint("the hand has no actuated joint (all fixed, mimic, passive or outside the hand"
                                  f"{why})", self.srdf_path or self.urdf_path)
        self._index = {j.name: i for i, j in enumerate(self.joints)}
        self._actuated_index = {n: i for i, n in enumerate(self.actuated)}
        self.lower = np.array([self.joint[n].lower for n in self.actuated])
        self.upper = np.array([self.joint[n].upper for n in self.actuated])
        self.open_q = np.array([self.joint[n].open for n in self.actuated])
        self.closed_q = np.array([self.joint[n].closed for n in self.actuated])
        self._prepare_coupling()

        self.fingers = self._build_fingers(self.choice.fingers, srdf_model)
        placed = pin.GeometryData(self.geom)
        if self.choice.palm is not None:  # inferred from the tree
            self._drop_linkage_bars(placed)
        self.finger = {f.name: f for f in self.fingers}
        self.joint_tips = self._build_joint_tips()
        given = set(srdf_model.group_states.get(open_state, {})) if srdf_model is not None else set()
        self.opened_apart = self._open_tips_apart(given, placed)
        self.opened_apart |= self._open_jaws(given - set(self.opened_apart), placed)
        self._break_closing_ties(placed)
        self.collision_pairs = self._collision_pairs(srdf_model)
        if srdf_text is None:
            srdf_text = write_srdf(self)
        self.srdf_text = srdf_text
        self.srdf_sha256 = hashlib.sha256(srdf_text.encode()).hexdigest()

    def _open_state(self, srdf: Srdf | None, name: str) -> str:
        """The SRDF group_state that is the open pose: `name`, which the SRDF must have unless it is the default
        "open" (then matched in any case: MoveIt configurations often say "Open"; without one, the open pose comes
        from the limits)."""
        states = srdf.group_states if srdf is not None else {}
        if name in states:
            return name
        if name == "open":
            return next((state for state in states if state.lower() == "open"), name)
        if srdf is None:
            raise HandDescriptionError(f"--open-state {name}: there is no SRDF to take it from", self.urdf_path)
        raise HandDescriptionError(f"--open-state {name}: the SRDF has no group_state of that name (it has: "
                                   f"{', '.join(sorted(states)) or 'none'})", self.srdf_path)

    def _read_files(self, packages: PackageIndex, args: dict[str, str]) -> tuple[str, str | None]:
        """The URDF and SRDF texts, `.xacro` ones expanded; BadXacroArgument for an argument no file declares."""
        files = [p for p in (self.urdf_path, self.srdf_path) if p is not None]
        texts: list[str] = []
        declared: set[str] = set()
        for path in files:
            read_text(path)  # the same missing-file error for every kind of file
            if is_xacro(path):
                text, names = expand(path, args, packages)
                limits.FILE_BYTES.check(len(text), path, element="xacro output")
                texts.append(text)
                declared |= names
            else:
                texts.append(read_text(path))
        if args and not any(is_xacro(p) for p in files):
            raise BadXacroArgument(f"--xacro-arg given, but {', '.join(map(str, files))} is no .xacro file")
        check_declared(args, declared, [p for p in files if is_xacro(p)])
        return texts[0], texts[1] if len(texts) > 1 else None

    @property
    def hand_joints(self) -> list[str]:
        """The moving joints that belong to the hand (every joint of `joints` that is not `outside`)."""
        return [j.name for j in self.joints if j.kind != "outside"]

    def _outside_joints(self) -> list[str]:
        """Moving joints that are not the hand's: not below the palm, or above the end effector's parent_link."""
        below = self.tree.subtree_joints(self.palm)
        above = set(self.tree.joints_above(self.choice.boundary)) if self.choice.boundary else set()
        return [j for j in self.tree.joints if j in self.tree.moving and (j not in below or j in above)]

    # ----------------------------------------------------------------------------------------- loading

    def _resolve_meshes(self, doc: XmlDocument, packages: PackageIndex) -> None:
        """Rewrite every collision mesh filename to an absolute path, failing clearly when it is missing."""
        base = self.urdf_path.resolve().parent
        total = 0
        for link in doc.root.findall("link"):
            for mesh in link.findall("collision/geometry/mesh"):
                filename = mesh.get("filename", "")
                where = f"link '{link.get('name')}'"
                path = find_mesh(filename, base, packages, self.urdf_path, doc.line(mesh), where)
                if path is None:
                    said = _package_said(filename, packages, self.urdf_path)
                    raise MissingMesh(f"mesh file '{filename}' not found{said}", self.urdf_path, doc.line(mesh), where)
                if (absent := _no_mesh_inside(path)) is not None:
                    raise MissingMesh(f"mesh file '{filename}' ({path}) {absent}", self.urdf_path, doc.line(mesh),
                                      where)
                total += limits.check_mesh(path, self.urdf_path, doc.line(mesh), where)
                limits.MESH_TOTAL_BYTES.check(total, self.urdf_path, doc.line(mesh), where)
                mesh.set("filename", str(path))
            # Visual meshes are not needed by zee; dropping them keeps a missing visual file harmless.
            for visual in link.findall("visual"):
                link.remove(visual)

    def _check_mesh_volumes(self) -> None:
        """Refuse flat or tiny collision meshes: coal's convex hull (qhull) crashes the process on them."""
        for obj in self.geom.geometryObjects:
            if not isinstance(obj.geometry, coal.BVHModelBase):
                continue
            vertices = np.asarray(obj.geometry.vertices())
            if len(vertices) >= 4:
                centred = vertices - vertices.mean(axis=0)
                spread = np.linalg.eigvalsh(centred.T @ centred)  # ascending; the smallest is the flat direction
                if spread[0] > 1e-12 * spread[-1]:
                    continue
            link = self.model.frames[obj.parentFrame].name
            raise DegenerateMesh(
                f"collision mesh '{obj.meshPath}' has no volume ({len(vertices)} vertices, all in one plane or "
                "line); give the link a solid mesh or a primitive shape", self.urdf_path, None, f"link '{link}'",
            )

    def _build_joints(
        self, doc: XmlDocument, urdf_joints: dict[str, ET.Element], srdf: Srdf | None, open_state: str
    ) -> list[Joint]:
        mimic_tags = {n: tag for n, e in urdf_joints.items() if (tag := e.find("mimic")) is not None}
        for name, tag in mimic_tags.items():
            if tag.get("joint") not in urdf_joints:
                raise UnknownReference(
                    f"mimics joint '{tag.get('joint')}', which the URDF lacks", self.urdf_path, doc.line(tag),
                    f"joint '{name}'",
                )
        open_values = srdf.group_states.get(open_state, {}) if srdf is not None else {}
        passive = srdf.passive if srdf is not None else set()
        unlisted: list[str] = []  # hand joints the chosen end effector's group leaves out (a MoveIt hand group)
        if srdf is not None and self.choice.end_effector is not None and self.choice.palm is not None:
            group = srdf.end_effector_group(self.choice.end_effector)
            listed = srdf.group_joints(group, self.tree)
            below = self.tree.subtree_joints(self.choice.palm)
            # Only a group that names joints of the hand says which it moves: an end effector whose group is the
            # arm (ROBOTIS's open_manipulator_x.srdf) names none of them.
            unlisted = [j for j in self.tree.joints if j in below and j in self.tree.moving and j not in listed
                        and j not in mimic_tags and j not in passive] if listed & below & self.tree.moving else []
            if unlisted:
                log.warning("%s: %d joints of the hand are not in the end effector's group '%s', held open: %s",
                            self.srdf_path.name if self.srdf_path else "", len(unlisted), group, ", ".join(unlisted))
            passive = passive | set(unlisted)
        outside = set(self.outside)
        joints: list[Joint] = []
        raw: dict[str, Joint] = {}
        unset: list[str] = []  # actuated joints without a velocity or effort limit
        locked: list[str] = []  # joints whose limits are equal: nothing to drive
        leaders = {tag.get("joint") for tag in mimic_tags.values()}
        idle: list[str] = []  # joints that move no collision geometry: transmissions, frames
        followers: dict[str, list[str]] = {}
        for follower, tag in mimic_tags.items():
            followers.setdefault(tag.get("joint", ""), []).append(follower)

        def moves_geometry(joint: str, seen: frozenset[str] = frozenset()) -> bool:
            child = _link_of(urdf_joints[joint], "child")
            return any(link in self.tree.geometry for link in self.tree.subtree(child)) or any(
                moves_geometry(f, seen | {joint}) for f in followers.get(joint, []) if f not in seen)

        for name in list(self.model.names)[1:]:
            element = urdf_joints[name]
            jtype = element.get("type", "")
            limit = element.find("limit")
            if jtype == "continuous":
                lower, upper = -math.pi, math.pi
            elif limit is None or limit.get("lower") is None or limit.get("upper") is None:
                raise HandDescriptionError(
                    "has no <limit lower upper>", self.urdf_path, doc.line(element), f"joint '{name}'"
                )
            else:
                lower, upper = _float(limit, "lower", doc), _float(limit, "upper", doc)
            if lower > upper:
                raise HandDescriptionError(
                    f"lower limit {lower} above upper limit {upper}", self.urdf_path, doc.line(element),
                    f"joint '{name}'",
                )
            kind: JointKind = ("outside" if name in outside else "mimic" if name in mimic_tags
                    else "passive" if name in passive else "actuated")
            if kind == "actuated" and lower == upper and name not in leaders:
                kind = "passive"
                locked.append(name)
            elif kind == "actuated" and not moves_geometry(name):
                kind = "passive"
                idle.append(name)
            open_value = min(max(open_values.get(name, 0.0), lower), upper)
            velocity, effort = (_float(limit, a, doc, default=0.0) if limit is not None else 0.0
                                for a in ("velocity", "effort"))
            if (velocity <= 0 or effort <= 0) and kind == "actuated":
                unset.append(name)
            raw[name] = Joint(
                name, cast(JointType, jtype), kind, lower, upper,  # a URDF type: JointInfo names the three zee moves
                velocity if velocity > 0 else DEFAULT_VELOCITY, effort if effort > 0 else DEFAULT_EFFORT,
                _link_of(element, "parent"), _link_of(element, "child"), open_value,
            )
        if locked:
            log.warning("%s: %d joints have equal lower and upper limits, locked: not actuated, held there: %s",
                        self.urdf_path.name, len(locked), ", ".join(locked))
        if idle:
            log.warning("%s: %d joints move no collision geometry (a transmission, a frame): not actuated, held "
                        "open: %s", self.urdf_path.name, len(idle), ", ".join(idle))
        if unset:  # one warning for the whole hand, not one per joint
            log.warning("%s: %d actuated joints give no velocity or effort limit (0 or missing): %s; using "
                        "%g rad/s (m/s) and %g N·m (N) there", self.urdf_path.name, len(unset),
                        ", ".join(unset), DEFAULT_VELOCITY, DEFAULT_EFFORT)
        for name in raw:
            joint = raw[name]
            if joint.kind == "mimic":
                coupling = self._flatten_mimic(name, mimic_tags, raw, doc)
                open_value = coupling.value(raw[coupling.leader].open)
                joint = Joint(**{**joint.__dict__, "coupling": coupling, "open": open_value})
            joints.append(joint)
        return joints

    def _flatten_mimic(
        self, name: str, tags: dict[str, ET.Element], joints: dict[str, Joint], doc: XmlDocument
    ) -> Coupling:
        steps: list[MimicStep] = []
        seen = [name]
        current = name
        while current in tags:
            tag = tags[current]
            follower = joints[current]
            expression = tag.get("nlFunPos")
            if expression is not None:
                try:
                    function = compile_expression(expression)
                except ExpressionError as exc:
                    where = f"joint '{current}'"
                    raise BadExpression(f"nlFunPos {exc}", self.urdf_path, doc.line(tag), where) from None
                step = MimicStep(expression=expression, function=function, clamp=(follower.lower, follower.upper))
            else:
                step = MimicStep(_float(tag, "multiplier", doc, 1.0), _float(tag, "offset", doc, 0.0))
            steps.append(step)
            current = tag.get("joint", "")
            if current in seen:
                raise MimicCycle(" -> ".join([*seen, current]), self.urdf_path, doc.line(tag), f"joint '{name}'")
            seen.append(current)
        if current not in joints:
            raise UnknownReference(f"mimic chain ends at '{current}', which is not a moving joint", self.urdf_path)
        coupling = Coupling(current, tuple(reversed(steps)))
        leader = joints[current]
        for x in np.linspace(leader.lower, leader.upper, 9):  # reject expressions that fail inside the range
            try:
                coupling.value(float(x))
            except ExpressionError as exc:
                raise BadExpression(f"nlFunPos {exc}", self.urdf_path, None, f"joint '{name}'") from None
        return coupling

    def _build_fingers(self, specs: tuple[ChainSpec, ...], srdf: Srdf | None) -> list[Finger]:
        fingers = []
        outside = set(self.outside)
        for spec in specs:
            group, base, tip = spec.name, spec.base, spec.tip
            chain_links = [tip]
            while chain_links[-1] != base:
                if chain_links[-1] not in self.link_parent:
                    raise UnknownReference(
                        f"link '{base}' is not an ancestor of '{tip}'", self.srdf_path,
                        srdf.line(group) if srdf is not None and group in srdf.groups else None, f"group '{group}'",
                    )
                chain_links.append(self.link_parent[chain_links[-1]][1])
            chain_joints = tuple(
                j for link in reversed(chain_links[:-1])
                if (j := self.link_parent[link][0]) in self._index and j not in outside
            )
            fingertip, geometries = tip, tuple[int, ...]()
            for link in chain_links[:-1]:
                ids = self._link_geometries(link)
                if ids:
                    fingertip, geometries = link, ids
                    break
            fingers.append(Finger(group, base, tip, fingertip, chain_joints, geometries))
        return sorted(fingers, key=lambda f: f.name)

    def _link_geometries(self, link: str) -> tuple[int, ...]:
        return tuple(
            i for i, g in enumerate(self.geom.geometryObjects) if self.model.frames[g.parentFrame].name == link
        )

    def link_frame(self, link: str) -> pin.Frame:
        """The Pinocchio frame of a link. By type: a URDF may give a joint the name of a link (Unitree's G1 with
        BrainCo hands names both `right_thumb_tip`), and a frame asked by name alone is then ambiguous."""
        return self.model.frames[self.model.getFrameId(link, pin.FrameType.BODY)]

    def _pin_ancestors(self, joint_id: int) -> list[int]:
        chain = []
        while joint_id > 0:
            chain.append(joint_id)
            joint_id = self.model.parents[joint_id]
        return chain

    def _build_joint_tips(self) -> dict[str, tuple[str, ...]]:
        """Actuated joint -> fingers whose tip lies below it or below a joint that mimics it."""
        movers: dict[str, set[str]] = {n: {n} for n in self.actuated}
        for j in self.joints:
            if j.coupling is not None and j.coupling.leader in movers:
                movers[j.coupling.leader].add(j.name)
        self._tip_ancestors: dict[str, list[str]] = {}
        for f in self.fingers:
            frame = self.link_frame(f.fingertip)
            self._tip_ancestors[f.name] = [self.model.names[i] for i in self._pin_ancestors(frame.parentJoint)]
        return {
            a: tuple(f.name for f in self.fingers if movers[a] & set(self._tip_ancestors[f.name]))
            for a in self.actuated
        }

    def _drop_linkage_bars(self, placed: pin.GeometryData) -> None:
        """Inferred fingers that are two bars of one linkage, a loop the URDF cut open (the classic Robotiq 2F-85's
        outer finger and its pad): driven by the same joints and touching at the open pose and halfway to closed
        (at the closed limit a loop modelled loosely may have come apart by a millimetre or two; two jaws closed at
        zero are centimetres apart there). The bar with fewer moving joints (on a tie, the later by name) is not a
        finger."""
        def drivers(f: Finger) -> set[str]:
            return {self.tree.driver(j) for j in f.chain}

        def halfway(joints: set[str]) -> np.ndarray:
            return self._open_but({d: 0.5 * (self.joint[d].open + self.joint[d].closed) for d in joints
                                   if d in self._actuated_index})

        bars: dict[str, str] = {}
        # One-body fingers driven with a finger of several bodies (kintree): a bar when it touches that finger,
        # open and halfway closed (a Robotiq inner knuckle, pinned to its inner finger); else a finger of its own
        # (the MIA hand's ring and little fingers, driven with the middle finger's motor).
        finger_named = {f.name: f for f in self.fingers}
        for name, other in self.choice.bars:
            bar, finger = finger_named[name], finger_named[other]
            if name in bars:
                continue
            links = self._chain_geometries(finger)
            touching = True
            for q in (self.open_q, halfway(drivers(bar))):
                self._place(placed, q)
                touching = touching and bool(bar.geometries) and self._gap(bar.geometries, links, placed) <= TOUCHING
            if touching:
                bars[name] = f"a one-body linkage bar driven with the finger ending at '{finger.tip_link}'"
        candidates = [(a, b) for a, b in self._touching_tips(placed) if drivers(a) == drivers(b)]
        for a, b in candidates:
            if a.name in bars or b.name in bars:
                continue
            self._place(placed, halfway(drivers(a)))
            if self._tip_gap(a, b, placed) <= TOUCHING:
                bar, finger = (a, b) if len(a.chain) < len(b.chain) else (b, a)
                bars[bar.name] = (f"a bar of the linkage ending at '{finger.tip_link}' (touching it open and "
                                  "halfway closed)")
        if bars:
            self.fingers = [f for f in self.fingers if f.name not in bars]
            self.choice = replace(self.choice, fingers=tuple(c for c in self.choice.fingers if c.name not in bars),
                                  dropped=(*self.choice.dropped, *bars.items()))
        if len(self.fingers) < 2:
            raise NotAHand(f"not a hand: fewer than two fingers branch from '{self.choice.palm}' ("
                           f"{'; '.join(f'{t}: {why}' for t, why in self.choice.dropped)})", self.urdf_path)

    def _chain_geometries(self, finger: Finger) -> tuple[int, ...]:
        """Collision geometries of every link of a finger, from below the palm to its tip link."""
        links = self.tree.ancestors(finger.tip_link)
        links = links[:links.index(finger.base_link)] if finger.base_link in links else links
        return tuple(i for link in links for i in self._link_geometries(link))

    def _open_tips_apart(self, given: set[str], placed: pin.GeometryData) -> dict[str, str]:
        """Zero clamped is no open pose where fingertips touch there (a Franka hand's fingers at 0 m, with no
        SRDF open state): the joints that move them and have no open value in the SRDF open at their other limit
        instead, kept only if no two fingertips touch there. Returns why, per joint moved."""
        touching = self._touching_tips(placed)
        joints = sorted({n for a, b in touching for n in self.tips_of([a.name, b.name])} - given,
                        key=self.actuated.index)
        if not touching or not joints:
            return {}
        before = {n: self.joint[n].open for n in joints}
        self._set_open({n: self.joint[n].closed for n in joints})
        if self._touching_tips(placed):  # touching either way (a hand closed by design): left as described
            self._set_open(before)
            return {}
        pairs = " and ".join(f"{a.name}–{b.name}" for a, b in touching)
        moved = {n: f"opens at {self.joint[n].open:g} (its other limit): at {before[n]:g} the tips {pairs} touch, "
                    "and no SRDF open state says otherwise" for n in joints}
        log.warning("%s: %s", self.urdf_path.name, "; ".join(f"{n} {why}" for n, why in moved.items()))
        return moved

    def _open_jaws(self, given: set[str], placed: pin.GeometryData) -> dict[str, str]:
        """A prismatic joint moving several tips is a gripper's jaws: without an SRDF open value it opens where
        they are farthest apart (so it closes where they are nearest). Zero clamped is often not that: Interbotix's
        jaws are shut at their lower limit, Baxter's at 0, and OpenManipulator-X's 0 lies between its limits with
        the jaws closing below it; taken as open, "closing" opened them. Returns why, per joint moved."""
        moved: dict[str, str] = {}
        for name in self.actuated:
            j, tips = self.joint[name], [self.finger[t] for t in self.joint_tips[name]]
            if j.type != "prismatic" or name in given or len(tips) < 2 or not all(f.geometries for f in tips):
                continue
            gaps = []  # of every pair of its tips, at the lower and at the upper limit
            for value in (j.lower, j.upper):
                self._place(placed, self._open_but({name: value}))
                gaps.append([self._tip_gap(a, b, placed) for k, a in enumerate(tips) for b in tips[k + 1:]])
            wide = 1 if sum(gaps[1]) > sum(gaps[0]) else 0
            widest = (j.lower, j.upper)[wide]
            # Jaws touching at both limits are a hand closed by design: left as described (as the Franka rule does).
            if sum(gaps[0]) != sum(gaps[1]) and j.open != widest and min(gaps[wide]) > TOUCHING:
                moved[name] = (f"opens at {widest:g}, where its jaws are farthest apart (zero clamped, {j.open:g}, "
                               f"is not), and closes at {j.upper if widest == j.lower else j.lower:g}; no SRDF open "
                               "state says otherwise")
                self._set_open({name: widest})
        if moved:
            log.warning("%s: %s", self.urdf_path.name, "; ".join(f"{n} {why}" for n, why in moved.items()))
        return moved

    def _touching_tips(self, placed: pin.GeometryData) -> list[tuple[Finger, Finger]]:
        """The pairs of fingers whose tips touch at the open pose (`placed` is left there)."""
        self._place(placed, self.open_q)
        return [(a, b) for k, a in enumerate(self.fingers) for b in self.fingers[k + 1:]
                if a.geometries and b.geometries and self._tip_gap(a, b, placed) <= TOUCHING]

    def _open_but(self, values: dict[str, float]) -> np.ndarray:
        """The open pose's actuated positions with these actuated joints at these values."""
        q = self.open_q.copy()
        for name, value in values.items():
            q[self.index(name)] = value
        return q

    def _place(self, placed: pin.GeometryData, q_act: np.ndarray) -> None:
        """Pose every geometry in `placed` at actuated positions `q_act`."""
        pin.updateGeometryPlacements(self.model, self.data, self.geom, placed,
                                     self.pin_configuration(self.full_positions(q_act)))

    def _tip_gap(self, a: Finger, b: Finger, placed: pin.GeometryData) -> float:
        """Distance between the tips of two fingers as `placed` poses them (≤ 0: touching or overlapping)."""
        return self._gap(a.geometries, b.geometries, placed)

    def _gap(self, first: tuple[int, ...], second: tuple[int, ...], placed: pin.GeometryData) -> float:
        """Smallest distance between two sets of geometries as `placed` poses them (≤ 0: touching)."""
        objects, request = self.geom.geometryObjects, coal.DistanceRequest()

        def gap(i: int, j: int) -> float:
            result = coal.DistanceResult()
            coal.distance(objects[i].geometry, coal.Transform3s(placed.oMg[i].rotation, placed.oMg[i].translation),
                          objects[j].geometry, coal.Transform3s(placed.oMg[j].rotation, placed.oMg[j].translation),
                          request, result)
            return float(result.min_distance)

        return min((gap(i, j) for i in first for j in second), default=math.inf)

    def _break_closing_ties(self, placed: pin.GeometryData) -> None:
        """A flexion joint moving one finger (zee.model.roles), with limits symmetric about open (the MIA hand's
        index, ±1.4 rad): the farther limit says nothing, and the lower one bent that index backwards. It closes
        towards the limit that brings the fingertip nearer the other fingertips at the open pose, as closing a
        hand does."""
        from zee.model.roles import FLEXION, joint_roles  # roles read a built model: imported here

        tied = [n for n in self.actuated if self.joint[n].upper - self.joint[n].open == self.joint[n].open
                - self.joint[n].lower and len(self.joint_tips[n]) == 1]
        if not tied:
            return
        roles = joint_roles(self)
        shapes = self.geom.geometryObjects
        for shape in shapes:
            shape.geometry.computeLocalAABB()

        def centre(q_act: np.ndarray, geometries: list[int]) -> np.ndarray:
            self._place(placed, q_act)
            return np.mean([placed.oMg[i].act(np.asarray(shapes[i].geometry.aabb_center)) for i in geometries], axis=0)

        ties: dict[str, bool] = {}
        for name in tied:
            j, tips = self.joint[name], self.joint_tips[name]
            if getattr(roles.get(name), "role", None) != FLEXION or not self.finger[tips[0]].geometries:
                continue  # a spread joint's tie is no closing direction: it stays at the lower limit
            finger = self.finger[tips[0]]
            others = [i for f in self.fingers if f.name != finger.name for i in f.geometries]
            if not others:
                continue
            target = centre(self.open_q, others)
            gaps = []
            for value in (j.lower, j.upper):
                gaps.append(float(np.linalg.norm(centre(self._open_but({name: value}), list(finger.geometries))
                                                 - target)))
            ties[name] = gaps[1] < gaps[0]
        if any(ties.values()):
            self.joints = [replace(j, tie_upper=True) if ties.get(j.name) else j for j in self.joints]
            self.joint = {j.name: j for j in self.joints}
            self.closed_q = np.array([self.joint[n].closed for n in self.actuated])

    def _set_open(self, values: dict[str, float]) -> None:
        """New open values for actuated joints; their mimic followers follow."""
        joints = []
        for j in self.joints:
            if j.name in values:
                j = Joint(**{**j.__dict__, "open": values[j.name]})
            elif j.coupling is not None and j.coupling.leader in values:
                j = Joint(**{**j.__dict__, "open": j.coupling.value(values[j.coupling.leader])})
            joints.append(j)
        self.joints = joints
        self.joint = {j.name: j for j in joints}
        self.open_q = np.array([self.joint[n].open for n in self.actuated])
        self.closed_q = np.array([self.joint[n].closed for n in self.actuated])

    def _collision_pairs(self, srdf: Srdf | None) -> list[tuple[int, int]]:
        """All geometry pairs of a hand link with a hand link or a link of the arm carrying the hand, except same
        or adjacent bodies (adjacent across links without geometry, as MoveIt takes them) and pairs the SRDF
        disables.

        The carrier is the palm's ancestors and what is fixed to them: the rest of a robot (a humanoid's legs, its
        other arm, its head) hangs from joints outside the hand, which zee holds at their open (often zero) value,
        so where it is relative to the hand says nothing about the hand (an iCub's thigh touched its hanging
        hand at the zero pose and stopped its little finger)."""
        objects = self.geom.geometryObjects
        link_of = [self.model.frames[g.parentFrame].name for g in objects]
        disabled = srdf.disabled if srdf is not None else set()
        with_geometry = {g.parentJoint for g in objects}
        carrier = set(self.tree.ancestors(self.palm))
        fixed_to = list(carrier)
        while fixed_to:
            for joint, child in self.tree.children.get(fixed_to.pop(), []):
                if joint not in self.tree.moving and child not in carrier and child not in self.hand_links:
                    carrier.add(child)
                    fixed_to.append(child)
        near = self.hand_links | carrier

        def body_parent(joint: int) -> int:
            """The nearest ancestor body that has geometry: links without any do not separate neighbours."""
            joint = self.model.parents[joint]
            while joint > 0 and joint not in with_geometry:
                joint = self.model.parents[joint]
            return joint

        pairs = []
        for a in range(len(objects)):
            for b in range(a + 1, len(objects)):
                ja, jb = objects[a].parentJoint, objects[b].parentJoint
                if ja == jb or (ja > 0 and body_parent(ja) == jb) or (jb > 0 and body_parent(jb) == ja):
                    continue
                if frozenset((link_of[a], link_of[b])) in disabled:
                    continue
                if link_of[a] not in self.hand_links and link_of[b] not in self.hand_links:
                    continue  # arm, wrist or base against each other: held still, never a hand's contact
                if link_of[a] not in near or link_of[b] not in near:
                    continue
                pairs.append((a, b))
        return pairs

    def _prepare_coupling(self) -> None:
        n, m = len(self.joints), len(self.actuated)
        self._S = np.zeros((n, m))
        self._b = np.zeros(n)
        self._nonlinear: list[tuple[int, int, Coupling]] = []
        for i, j in enumerate(self.joints):
            if j.kind == "actuated":
                self._S[i, self._actuated_index[j.name]] = 1.0
            elif j.coupling is None or j.coupling.leader not in self._actuated_index:  # passive: held open
                self._b[i] = j.open
            elif (lin := j.coupling.linear) is not None:
                self._S[i, self._actuated_index[j.coupling.leader]] = lin[0]
                self._b[i] = lin[1]
            else:
                self._nonlinear.append((i, self._actuated_index[j.coupling.leader], j.coupling))
        self._linear_mimic = [i for i, j in enumerate(self.joints) if j.kind == "mimic" and j.coupling is not None
                              and j.coupling.leader in self._actuated_index and j.coupling.linear is not None]
        self._mimic_lower = np.array([self.joints[i].lower for i in self._linear_mimic])
        self._mimic_upper = np.array([self.joints[i].upper for i in self._linear_mimic])
        self._idx_q = [self.model.joints[self.model.getJointId(j.name)].idx_q for j in self.joints]
        self._idx_v = [self.model.joints[self.model.getJointId(j.name)].idx_v for j in self.joints]
        nq = [self.model.joints[self.model.getJointId(j.name)].nq for j in self.joints]
        self._continuous = [i for i, n in enumerate(nq) if n == 2]

    def info(self, hand_id: str | None = None) -> HandInfo:
        """The model as published on `zee/<hand>/model`."""
        def mimic(j: Joint) -> MimicInfo | None:
            if j.coupling is None:
                return None
            linear = j.coupling.linear
            return MimicInfo(
                j.coupling.leader,
                linear[0] if linear else None,
                linear[1] if linear else None,
                [s.expression for s in j.coupling.steps if s.expression is not None],
            )

        return HandInfo(
            hand=hand_id or self.name,
            robot=self.name,
            urdf_sha256=self.urdf_sha256,
            srdf_sha256=self.srdf_sha256,
            joints=[
                JointInfo(j.name, j.type, j.kind, j.lower, j.upper, j.velocity, j.effort, j.open, j.closed, mimic(j))
                for j in self.joints
            ],
            actuated=list(self.actuated),
            fingers=[
                FingerInfo(f.name, f.base_link, f.tip_link, f.fingertip, list(f.chain), self.tips_of([f.name]))
                for f in self.fingers
            ],
            joint_tips={a: list(t) for a, t in self.joint_tips.items()},
            palm=self.palm,
            end_effector=self.choice.end_effector or "",
        )

    # ------------------------------------------------------------------------------------- kinematics

    def index(self, joint: str) -> int:
        """Position of an actuated joint in `actuated` (and in every q_act vector)."""
        return self._actuated_index[joint]

    def full_positions(self, q_act: np.ndarray, clamp: bool = True) -> np.ndarray:
        """Value of every non-fixed joint (order of `joints`) for actuated positions `q_act`; with `clamp`,
        linear mimic followers are held inside their own limits too (non-linear ones always are)."""
        full = self._S @ q_act + self._b
        if clamp and self._linear_mimic:
            rows = self._linear_mimic
            full[rows] = np.clip(full[rows], self._mimic_lower, self._mimic_upper)
        for i, a, coupling in self._nonlinear:
            full[i] = coupling.value(float(q_act[a]), clamp)
        return full

    def coupling_jacobian(self, q_act: np.ndarray, clamp: bool = True) -> np.ndarray:
        """d full_positions / d q_act (zero for a follower held at its limit)."""
        held: list[int] = []
        if clamp and self._linear_mimic:
            raw = (self._S @ q_act + self._b)[self._linear_mimic]
            outside = (raw < self._mimic_lower) | (raw > self._mimic_upper)
            held = [i for i, out in zip(self._linear_mimic, outside, strict=True) if out]
        if not self._nonlinear and not held:
            return self._S
        S = self._S.copy()
        S[held] = 0.0
        for i, a, coupling in self._nonlinear:
            S[i, a] = coupling.derivative(float(q_act[a]), clamp)
        return S

    def pin_configuration(self, full: np.ndarray) -> np.ndarray:
        q = np.zeros(self.model.nq)
        q[self._idx_q] = full
        for i in self._continuous:
            q[self._idx_q[i]], q[self._idx_q[i] + 1] = math.cos(full[i]), math.sin(full[i])
        return q

    def velocity_matrix(self) -> np.ndarray:
        """Maps joint velocities (order of `joints`) to Pinocchio's velocity vector."""
        V = np.zeros((self.model.nv, len(self.joints)))
        V[self._idx_v, range(len(self.joints))] = 1.0
        return V

    def tips_of(self, fingers: list[str] | tuple[str, ...]) -> list[str]:
        """Actuated joints that move any tip of `fingers`."""
        wanted = set(fingers)
        return [a for a in self.actuated if wanted & set(self.joint_tips[a])]

    def chain_depth(self, joint: str, finger: str) -> int:
        """How far from the palm `joint` (or its deepest follower on this finger's path) acts."""
        path = self._tip_ancestors[finger]  # from the tip up to the root
        movers = {joint} | {j.name for j in self.joints if j.coupling is not None and j.coupling.leader == joint}
        return max(len(path) - path.index(n) for n in movers if n in path)


# ----------------------------------------------------------------------------------------------- helpers


def _parsed(text: str, path: Path) -> XmlDocument:
    """The `<robot>` document of `text`. Lines of xacro output are not lines of the file, so errors about an
    expanded file name the element only."""
    doc = parse_xml(text, path, "robot")
    if is_xacro(path):
        doc.lines.clear()
    return doc


def _urdf_joints(doc: XmlDocument) -> dict[str, ET.Element]:
    joints = {}
    for element in doc.root.findall("joint"):
        name = element.get("name")
        if not name:
            raise HandDescriptionError("joint without a name", doc.path, doc.line(element))
        if name in joints:
            raise HandDescriptionError("joint defined twice", doc.path, doc.line(element), f"joint '{name}'")
        joints[name] = element
    return joints


def _link_of(joint: ET.Element, end: str) -> str:
    element = joint.find(end)
    return "" if element is None else element.get("link", "")


def _float(element: ET.Element, attr: str, doc: XmlDocument, default: float | None = None) -> float:
    text = element.get(attr)
    if text is None:
        if default is None:
            raise HandDescriptionError(f"missing attribute '{attr}'", doc.path, doc.line(element), f"<{element.tag}>")
        return default
    try:
        value = float(text)
    except ValueError:
        raise HandDescriptionError(
            f"attribute {attr}='{text}' is not a number", doc.path, doc.line(element), f"<{element.tag}>"
        ) from None
    if not math.isfinite(value):
        raise HandDescriptionError(f"attribute {attr}='{text}' is not finite", doc.path, doc.line(element))
    return value


def _no_mesh_inside(path: Path) -> str | None:
    """Why a mesh file that exists holds no mesh (empty, or a Git LFS pointer never fetched), or None."""
    with path.open("rb") as f:
        head = f.read(64)
    if not head:
        return "is empty"
    if head.startswith(b"version https://git-lfs.github.com/spec/"):
        return "is a Git LFS pointer, not the mesh: run `git lfs pull` in its repository"
    return None


def _package_said(filename: str, packages: PackageIndex, urdf: Path) -> str:
    """For a missing `package://` mesh: where its package was found, so a user can tell a wrong one."""
    if not filename.startswith("package://"):
        return ""
    package = filename[len("package://"):].partition("/")[0]
    return f" (package '{package}' is {packages.find(package, urdf)}; give the right one with --package-path DIR)"


def find_mesh(
    filename: str, base: Path, packages: PackageIndex, urdf: Path, line: int | None, where: str
) -> Path | None:
    """The file a URDF mesh ``filename`` names (``package://``, ``file://``, absolute, or relative to ``base``);
    None where there is none."""
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://"):].partition("/")
        path = packages.resolve(package, rest, urdf, line, where)
        if path.is_file():
            return path
        # iCub's meshes are in a folder named iCub beside iCub_manual, whose package.xml is named iCub.
        return next((other for folder in packages.folders_named(package, urdf) if (other := folder / rest).is_file()),
                    None)
    if filename.startswith("file://"):
        path = Path(filename[len("file://"):])
    else:
        path = Path(filename) if Path(filename).is_absolute() else base / filename
    if path.is_file():
        return path
    # A URDF generated on another machine names its meshes where that machine installed them, in ROS's layout
    # (`.../install/<package>/share/<package>/<rest>`): the package found here has them under the same <rest>.
    parts = path.parts
    if path.is_absolute() and "share" in parts[:-2]:
        k = len(parts) - 1 - parts[::-1].index("share", 2)
        directory = packages.find(parts[k + 1], urdf)
        if directory is not None and (moved := directory.joinpath(*parts[k + 2:])).is_file():
            return moved
    return None
