"""`zee srdf`: the hand zee inferred, written as a MoveIt-style SRDF for the user to review and edit.

One chain group per finger (palm to tip), an end-effector group with the fingers as subgroups, the end effector
itself with the palm as `parent_link` (the hand's boundary), an `open` group state, and `disable_collisions`
for adjacent links. Extracting with the written file gives the same catalog as extracting without it: the
catalog's `srdf_sha256` of an SRDF-less hand is the SHA-256 of exactly this text.
"""

from __future__ import annotations

from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

if TYPE_CHECKING:
    from zee.model.hand import HandModel


def _comment(text: str) -> str:
    return "<!-- " + text.replace("--", "- -") + " -->"


def write_srdf(hand: HandModel) -> str:
    """The SRDF text of `hand`'s fingers, palm, open pose and adjacent links."""
    names = {f.name for f in hand.fingers}
    group = "hand" if "hand" not in names else "zee_hand"
    lines = ['<?xml version="1.0" encoding="utf-8"?>',
             _comment("Written by zee from the URDF's kinematic tree; review and edit, then give it to zee."),
             f"<robot name={quoteattr(hand.name)}>",
             "  " + _comment(f"palm: {hand.palm}. {hand.choice.reason}.")]
    if hand.outside:
        lines.append("  " + _comment(f"outside the hand (held at their open value): {', '.join(hand.outside)}"))
    for finger in hand.fingers:
        lines += [f"  <group name={quoteattr(finger.name)}>",
                  f"    <chain base_link={quoteattr(finger.base_link)} tip_link={quoteattr(finger.tip_link)}/>",
                  "  </group>"]
    lines.append(f"  <group name={quoteattr(group)}>")
    lines += [f"    <group name={quoteattr(f.name)}/>" for f in hand.fingers]
    lines.append("  </group>")
    lines += ["  " + _comment(f"{joint} {why}") for joint, why in hand.opened_apart.items()]
    lines.append(f"  <group_state name=\"open\" group={quoteattr(group)}>")
    lines += [f"    <joint name={quoteattr(n)} value={quoteattr(repr(hand.joint[n].open))}/>" for n in hand.actuated]
    lines.append("  </group_state>")
    lines.append(f"  <end_effector name={quoteattr(group)} parent_link={quoteattr(hand.palm)} "
                 f"group={quoteattr(group)}/>")
    tree = hand.tree
    for parent, child in tree.joints.values():
        if child in hand.hand_links and parent in tree.geometry and child in tree.geometry:
            lines.append(f"  <disable_collisions link1={quoteattr(parent)} link2={quoteattr(child)} "
                         f"reason=\"Adjacent\"/>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
