"""URDF joint table in XBot2 order (spec §4.3), read with ``xml.etree`` only.

XBot2 lists joints by a depth-first pre-order walk from the root link, visiting each link's child
joints alphabetically (urdfdom keeps joints in a name-sorted map) and skipping fixed joints. The
emulator uses this to build its joint list the way a real server would; clients must still ask
``joint_names`` rather than rely on it.

Not :mod:`zee.model`'s reader, on purpose: this is the server's side of the protocol (urdfdom's reading of
the URDF the server serves: no meshes to resolve, no SRDF, lenient where urdfdom is), and an emulator that
shared the client's parser would hide the client's parsing bugs instead of meeting them.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Final

from zee.errors import HandDescriptionError

# AMBIGUOUS: URDF allows a <limit> without a usable velocity (0 or absent); an emulator still
# needs a finite slew rate, so such joints move at this default (rad/s or m/s).
DEFAULT_VELOCITY_LIMIT: Final = 1.0
DEFAULT_EFFORT_LIMIT: Final = 10.0

_MOVING_TYPES: Final = frozenset({"revolute", "continuous", "prismatic"})
# V3b removes a floating base from the list (§4.3); planar joints are not minimal-coordinate scalars.
_EXCLUDED_TYPES: Final = frozenset({"fixed", "floating"})


class UrdfError(HandDescriptionError, ValueError):
    """The URDF cannot be used to derive a joint list (a ValueError too, as it always was)."""

    code = "invalid_urdf"


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str
    parent: str
    child: str
    lower: float
    upper: float
    velocity: float
    effort: float
    damping: float
    friction: float
    mimic_joint: str | None
    mimic_multiplier: float
    mimic_offset: float


def _float_attr(elem: ET.Element | None, key: str, default: float) -> float:
    if elem is None or elem.get(key) is None:
        return default
    try:
        return float(elem.get(key, ""))
    except ValueError:
        raise UrdfError(f"attribute {key}={elem.get(key)!r} is not a number") from None


def parse_urdf_joints(urdf_text: str) -> list[UrdfJoint]:
    """Every ``<joint>`` of the robot, in file order, with limits and mimic data."""
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise UrdfError(f"URDF is not well-formed XML: {exc}") from None
    if root.tag != "robot":
        raise UrdfError(f"URDF root element is <{root.tag}>, expected <robot>")
    joints: list[UrdfJoint] = []
    for elem in root.findall("joint"):  # direct children only: <transmission> also nests <joint>
        name = elem.get("name")
        jtype = elem.get("type")
        parent = elem.find("parent")
        child = elem.find("child")
        if not name or not jtype or parent is None or child is None:
            raise UrdfError(f"joint {name!r} lacks name, type, parent or child")
        if jtype not in _MOVING_TYPES | _EXCLUDED_TYPES:
            raise UrdfError(f"joint {name!r} has unsupported type {jtype!r}")
        limit = elem.find("limit")
        dynamics = elem.find("dynamics")
        mimic = elem.find("mimic")
        if jtype == "continuous":
            lower, upper = -math.inf, math.inf
        else:
            lower = _float_attr(limit, "lower", -math.inf if limit is None else 0.0)
            upper = _float_attr(limit, "upper", math.inf if limit is None else 0.0)
        if lower > upper:
            raise UrdfError(f"joint {name!r} has lower limit {lower} above upper {upper}")
        velocity = _float_attr(limit, "velocity", DEFAULT_VELOCITY_LIMIT)
        if not velocity > 0.0 or not math.isfinite(velocity):
            velocity = DEFAULT_VELOCITY_LIMIT
        effort = _float_attr(limit, "effort", DEFAULT_EFFORT_LIMIT)
        if not effort > 0.0 or not math.isfinite(effort):
            effort = DEFAULT_EFFORT_LIMIT
        joints.append(
            UrdfJoint(
                name=name,
                type=jtype,
                parent=parent.get("link", ""),
                child=child.get("link", ""),
                lower=lower,
                upper=upper,
                velocity=velocity,
                effort=effort,
                damping=_float_attr(dynamics, "damping", 0.0),
                friction=_float_attr(dynamics, "friction", 0.0),
                mimic_joint=mimic.get("joint") if mimic is not None else None,
                # Standard URDF semantics; ROSEE's non-linear nlFunPos is deliberately ignored here.
                mimic_multiplier=_float_attr(mimic, "multiplier", 1.0),
                mimic_offset=_float_attr(mimic, "offset", 0.0),
            )
        )
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise UrdfError("URDF has duplicate joint names")
    return joints


def xbot2_joint_order(urdf_text: str) -> list[UrdfJoint]:
    """Non-fixed, non-floating joints in XBot2 order (§4.3)."""
    joints = parse_urdf_joints(urdf_text)
    children: dict[str, list[UrdfJoint]] = {}
    child_links: set[str] = set()
    links: set[str] = set()
    for j in joints:
        if j.child in child_links:
            raise UrdfError(f"link {j.child!r} has more than one parent joint")
        child_links.add(j.child)
        links.update((j.parent, j.child))
        children.setdefault(j.parent, []).append(j)
    roots = sorted(links - child_links)
    if not joints:
        return []
    if len(roots) != 1:
        raise UrdfError(f"URDF must have exactly one root link, found {roots}")
    ordered: list[UrdfJoint] = []
    stack: list[UrdfJoint] = sorted(children.get(roots[0], []), key=lambda j: j.name, reverse=True)
    visited: set[str] = set()
    while stack:  # explicit stack: deep chains must not hit Python's recursion limit
        joint = stack.pop()
        if joint.name in visited:
            raise UrdfError(f"URDF kinematic graph has a loop at joint {joint.name!r}")
        visited.add(joint.name)
        if joint.type not in _EXCLUDED_TYPES:
            ordered.append(joint)
        # Codepoint order of str equals the byte order of std::map<std::string> for UTF-8 names.
        stack.extend(sorted(children.get(joint.child, []), key=lambda j: j.name, reverse=True))
    if len(visited) != len(joints):
        raise UrdfError("URDF has joints not reachable from its root link")
    return ordered
