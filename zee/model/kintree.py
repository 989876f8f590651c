"""A URDF's kinematic tree, and the hand inferred from it when no SRDF says where the fingers are.

Inference (from a start link, the URDF root by default):

* the **palm** is the first link, walking down from the start, where two or more *moving branches* leave: child
  joints below which a moving joint leads to a link with collision geometry. While only one such branch
  leaves a link, the walk follows it (an arm, a wrist, a mobile base: their joints lie upstream of the palm);
* unless hands hang below that link on arms: links with two or more moving branches of their own, reached through
  ARM_JOINTS moving joints or more and ARM_LENGTH of joint offsets or more (a humanoid's pelvis, whose legs and
  torso branch, carries two hands on its arms; a quadruped's trunk one on its arm). Then the hand is the one
  below, and with several there is no telling which is meant: `SeveralHands` names their palms, and a start
  link (``--palm``) chooses. A finger that branches nearer is part of the hand (the SCHUNK SVH's ring and little
  fingers hang from a palm link of their own, one joint from the palm; an Inspire thumb's linkage bars branch
  three joints but 4 cm from it);
* the **fingers** are the paths from the palm to the leaves below it that pass a moving joint and reach a link
  with geometry after it, and not arms (more than FINGER_ACTUATORS actuated joints over ARM_LENGTH or more: a
  robot with no hand is not a hand); each is named after its fingertip, the last link with geometry on it. A path whose
  moving joints are a strict beginning of another finger's (a sensor frame on a middle phalanx) is part of that
  finger, of two paths with the same moving joints the one reaching the deepest geometry is kept, and a one-body
  branch driven only by actuators that also drive a finger of several bodies may be a linkage bar (a Robotiq inner
  knuckle): the hand model drops it when it touches that finger (`Inference.bars`).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property

from zee.errors import HandDescriptionError

# What makes the chain from a branching link to a hand below it an arm, not a finger: its moving joints, and the
# length of its joint offsets (a finger is rarely 15 cm long from the palm; an arm, even a small humanoid's, is more).
ARM_JOINTS = 2
ARM_LENGTH = 0.15  # m
# A finger has at most five joints of its own (a Shadow little finger's LFJ1-5) or is short: a chain from the palm
# with more actuators and ARM_LENGTH of joint offsets is an arm (6 or 7 joints), as on a robot with no hand, whose
# torso would otherwise pass for a palm (a PAL Hey5 finger has seven joints, its linkage cut open, in 7 cm).
FINGER_ACTUATORS = 5


class NotAHand(HandDescriptionError):
    """No link of the tree has two moving chains branching towards geometry: nothing to grasp with."""

    code = "not_a_hand"


class SeveralHands(HandDescriptionError):
    """Several hands hang below the start link (a humanoid, a robot with two arms): which one is meant?"""

    code = "several_hands"


@dataclass(frozen=True)
class ChainSpec:
    """A finger as a chain from `base` (the palm) to `tip`."""

    name: str
    base: str
    tip: str


@dataclass(frozen=True)
class Inference:
    palm: str
    fingers: tuple[ChainSpec, ...]
    dropped: tuple[tuple[str, str], ...] = ()  # (tip link, why it is not a finger)
    # (one-body finger, a finger of several bodies driving it), by name: a linkage bar (a Robotiq inner knuckle)
    # when it touches such a finger, which the hand model tells from their geometry.
    bars: tuple[tuple[str, str], ...] = ()


@dataclass
class KinTree:
    """Links and joints of a URDF as a tree. `moving` are the non-fixed joints; `geometry` the links with
    collision shapes; `leader` maps a mimic joint to the joint it follows."""

    links: list[str]
    joints: dict[str, tuple[str, str]]  # joint -> (parent link, child link), URDF order
    moving: set[str]
    geometry: set[str]
    leader: dict[str, str] = field(default_factory=dict)
    offset: dict[str, float] = field(default_factory=dict)  # joint -> length of its origin's translation (m)

    @classmethod
    def from_urdf(cls, root: ET.Element) -> KinTree:
        links = [e.get("name", "") for e in root.findall("link")]
        joints, moving, leader, offset = {}, set(), {}, {}
        for e in root.findall("joint"):
            name = e.get("name", "")
            offset[name] = _length((origin.get("xyz") or "") if (origin := e.find("origin")) is not None else "")
            parent, child = e.find("parent"), e.find("child")
            joints[name] = ("" if parent is None else parent.get("link", ""),
                            "" if child is None else child.get("link", ""))
            if e.get("type") not in (None, "fixed", "floating", "planar"):
                moving.add(name)
            if (mimic := e.find("mimic")) is not None and mimic.get("joint"):
                leader[name] = mimic.get("joint", "")
        geometry = {e.get("name", "") for e in root.findall("link") if e.find("collision") is not None}
        return cls(links, joints, moving, geometry, leader, offset)

    @cached_property
    def parent(self) -> dict[str, tuple[str, str]]:
        """child link -> (joint, parent link)"""
        return {child: (joint, parent) for joint, (parent, child) in self.joints.items()}

    @cached_property
    def children(self) -> dict[str, list[tuple[str, str]]]:
        """link -> [(joint, child link)] in URDF order"""
        out: dict[str, list[tuple[str, str]]] = {}
        for joint, (parent, child) in self.joints.items():
            out.setdefault(parent, []).append((joint, child))
        return out

    @cached_property
    def root(self) -> str:
        roots = [link for link in self.links if link not in self.parent]
        return roots[0] if roots else (self.links[0] if self.links else "")

    def ancestors(self, link: str) -> list[str]:
        """`link` and every link above it, up to the root."""
        out = [link]
        while out[-1] in self.parent:
            out.append(self.parent[out[-1]][1])
        return out

    def joints_above(self, link: str) -> list[str]:
        """The joints from the root down to `link`, root first."""
        return [self.parent[a][0] for a in reversed(self.ancestors(link)) if a in self.parent]

    def subtree(self, link: str) -> Iterator[str]:
        """`link` and every link below it, depth first in URDF order."""
        yield link
        for _, child in self.children.get(link, []):
            yield from self.subtree(child)

    def subtree_joints(self, link: str) -> set[str]:
        return {self.parent[c][0] for c in self.subtree(link) if c != link}

    def common_ancestor(self, links: list[str]) -> str:
        """The deepest link that is `links[i]` or above it for every i."""
        paths = [list(reversed(self.ancestors(link))) for link in links]
        common = self.root
        for level in zip(*paths, strict=False):
            if len(set(level)) != 1:
                break
            common = level[0]
        return common

    def driver(self, joint: str) -> str:
        """The joint that finally drives `joint` through its mimic chain."""
        seen = {joint}
        while joint in self.leader and self.leader[joint] not in seen:
            joint = self.leader[joint]
            seen.add(joint)
        return joint

    # ---------------------------------------------------------------------------------------- inference

    def _reaches_geometry(self, link: str, moved: bool) -> bool:
        """Whether below `link` (itself included when `moved`) a moving joint leads to geometry."""
        if moved and link in self.geometry:
            return True
        return any(self._reaches_geometry(child, moved or joint in self.moving)
                   for joint, child in self.children.get(link, []))

    def moving_branches(self, link: str) -> list[tuple[str, str]]:
        return [(joint, child) for joint, child in self.children.get(link, [])
                if self._reaches_geometry(child, joint in self.moving)]

    def infer(self, start: str | None = None) -> Inference:
        """The palm and fingers below `start` (see the module docstring); NotAHand when none."""
        link = start or self.root
        walked = [link]
        while len(branches := self.moving_branches(link)) == 1:
            link = branches[0][1]
            walked.append(link)
        if not branches:
            raise NotAHand(
                f"not a hand: below '{start or self.root}' no link has two or more moving chains branching "
                f"towards links with collision geometry (followed {' -> '.join(walked)})"
            )
        palms = self.palms(link)
        if len(palms) > 1:
            raise SeveralHands(f"several hands below '{link}', on arms: palms {', '.join(repr(p) for p in palms)}; "
                               f"choose one with --palm LINK")
        return self._fingers(palms[0])

    def palms(self, link: str) -> list[str]:
        """The palms at branching `link`: those of the hands that hang below it on arms, else `link` itself."""
        found: list[str] = []

        def walk(at: str, moved: int, length: float) -> None:
            for joint, child in self.children.get(at, []):
                now, far = moved + (joint in self.moving), length + self.offset.get(joint, 0.0)
                if now >= ARM_JOINTS and far >= ARM_LENGTH and len(self.moving_branches(child)) >= 2:
                    found.extend(self.palms(child))
                else:
                    walk(child, now, far)

        walk(link, 0, 0.0)
        return found or [link]

    def span(self, top: str, link: str) -> float:
        """Sum of the joint offsets from the first moving joint below `top` down to `link` (one of its
        descendants), m: how long a chain is, wherever on `top` it starts."""
        chain = self.joints_above(link)[len(self.joints_above(top)):]
        first = next((k for k, joint in enumerate(chain) if joint in self.moving), len(chain))
        return sum(self.offset.get(joint, 0.0) for joint in chain[first + 1:])

    def _fingers(self, palm: str) -> Inference:
        # (tip, moving joints, links with geometry after the first moving joint) of every candidate path
        candidates: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = []

        def walk(link: str, moving: tuple[str, ...], bodies: tuple[str, ...]) -> None:
            below = self.children.get(link, [])
            if not below and moving and bodies:
                candidates.append((link, moving, bodies))
            for joint, child in below:
                now = (*moving, joint) if joint in self.moving else moving
                walk(child, now, (*bodies, child) if now and child in self.geometry else bodies)

        walk(palm, (), ())
        dropped: list[tuple[str, str]] = []
        arms: list[str] = []  # tips of chains with an arm's actuators
        kept: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = []
        for index, (tip, moving, bodies) in enumerate(candidates):
            longer = next((t for t, m, _ in candidates if len(m) > len(moving) and m[:len(moving)] == moving), None)
            # Of the paths after the same moving joints: the one with the most bodies, then the first.
            rivals = [i for i, (_, m, _) in enumerate(candidates) if m == moving]
            best = max(rivals, key=lambda i: (len(candidates[i][2]), -i))
            if len({self.driver(j) for j in moving}) > FINGER_ACTUATORS and self.span(palm, tip) >= ARM_LENGTH:
                arms.append(tip)
            elif longer is not None:
                dropped.append((tip, f"branches off the finger ending at '{longer}'"))
            elif best != index:
                dropped.append((tip, f"a frame beside the tip '{candidates[best][0]}' after the same joints"))
            else:
                kept.append((tip, moving, bodies))
        tips = [bodies[-1] for _, _, bodies in kept]
        # Named after its fingertip, the last link with geometry: a frame after it may hang from another joint
        # (the PR2's right finger ends in r_gripper_l_finger_tip_frame).
        names = [bodies[-1] if tips.count(bodies[-1]) == 1 else tip for tip, _, bodies in kept]
        fingers = [ChainSpec(name, palm, tip) for name, (tip, _, _) in zip(names, kept, strict=True)]
        bars = [(name, other) for name, (_, moving, bodies) in zip(names, kept, strict=True) if len(bodies) == 1
                for other, (_, m, b) in zip(names, kept, strict=True)
                if len(b) > 1 and {self.driver(j) for j in moving} <= {self.driver(j) for j in m}]
        if arms:  # first, and once: an arm ends in many frames
            dropped.insert(0, (", ".join(arms), f"arms, not fingers: more than {FINGER_ACTUATORS} actuated joints "
                                                f"over {100 * ARM_LENGTH:g} cm or more from '{palm}' to each"))
        if len(fingers) < 2:
            raise NotAHand(f"not a hand: fewer than two fingers branch from '{palm}' "
                           f"({'; '.join(f'{t}: {why}' for t, why in dropped) or 'no candidate'})")
        return Inference(palm, tuple(fingers), tuple(dropped), tuple(bars))


def _length(xyz: str) -> float:
    """Length of a URDF origin's translation ("x y z"); 0 where it is missing or not three numbers (urdfdom
    reports a malformed one when the model is built)."""
    try:
        x, y, z = (float(v) for v in xyz.split())
    except ValueError:
        return 0.0
    return math.sqrt(x * x + y * y + z * z)
