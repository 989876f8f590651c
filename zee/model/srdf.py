"""The parts of an SRDF zee uses, validated against the URDF, and the choice of the hand's end effector.

End effector choice (every `<end_effector>` is considered):

* an end effector whose group has subgroups has those subgroups as fingers;
* one whose group has none (MoveIt's usual `hand` group of links and joints) gets its fingers inferred inside
  the group, from the group's topmost link down (`zee.model.kintree`);
* one that comes out with fewer than two fingers but names a chain as `parent_group` is a *per-finger* end
  effector (as Shadow's `rh_fftip_ee`): that chain is one finger, and all per-finger end effectors together are
  one candidate hand;
* the default is the candidate with the most fingers; on a tie a whole-hand end effector wins over the
  per-finger ones, then the one written first. `--end-effector NAME` picks one (naming a per-finger end
  effector picks them all). The chosen end effector's `parent_link` marks the hand's boundary.

Without `<end_effector>`, every chain group without subgroups is a finger, unless a hand hangs below its tip (an
arm's group in a MoveIt SRDF written for arm planning): then the fingers are inferred below the deepest such tip,
which marks the hand's boundary. A group whose links branch (MoveIt's `gripper` group naming both jaws' joints)
is a hand's, not a finger: with no finger chain, the fingers are inferred inside the first such group. Without
any of these, the fingers are inferred from the whole URDF.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass

from zee.errors import HandDescriptionError, UnknownReference, ZeeError
from zee.model.kintree import ChainSpec, KinTree, NotAHand, SeveralHands
from zee.model.xmlfile import XmlDocument


class UnknownEndEffector(ZeeError):
    code = "unknown_end_effector"


class NoFingers(HandDescriptionError):
    """Nothing in the description gives two or more fingers; says what was examined."""

    code = "no_fingers"


@dataclass(frozen=True)
class HandChoice:
    """Which fingers make the hand, and why."""

    fingers: tuple[ChainSpec, ...]
    end_effector: str | None  # the chosen <end_effector>, if any
    boundary: str | None  # its parent_link: joints above it are outside the hand
    palm: str | None  # the inferred palm, when the fingers were inferred
    reason: str
    dropped: tuple[tuple[str, str], ...] = ()  # inferred: (tip link, why it is not a finger)
    bars: tuple[tuple[str, str], ...] = ()  # inferred: linkage bar candidates (`kintree.Inference.bars`)


def _float(element: ET.Element, attr: str, doc: XmlDocument) -> float:
    text = element.get(attr)
    try:
        value = float(text) if text is not None else math.nan
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise HandDescriptionError(f"attribute {attr}={text!r} is not a finite number", doc.path, doc.line(element),
                                   f"<{element.tag}>")
    return value


class Srdf:
    """An SRDF checked against the URDF's links and joints: every name it uses exists."""

    def __init__(self, doc: XmlDocument, links: set[str], joint_child: dict[str, str]) -> None:
        self.doc = doc
        self.joint_child = joint_child
        root = doc.root
        virtual = {v.get("name", "") for v in root.findall("virtual_joint")}
        joints = set(joint_child)

        def check(element: ET.Element, attr: str, known: set[str], what: str, where: str) -> str:
            value = element.get(attr, "")
            if value not in known:
                problem = f"names {what} '{value}', which the URDF lacks"
                raise UnknownReference(problem, doc.path, doc.line(element), where)
            return value

        self.groups: dict[str, ET.Element] = {}
        for g in root.findall("group"):
            name = g.get("name", "")
            where = f"group '{name}'"
            for c in g.findall("chain"):
                check(c, "base_link", links, "link", where)
                check(c, "tip_link", links, "link", where)
            for el in g.findall("link"):
                check(el, "name", links, "link", where)
            for el in g.findall("joint"):
                check(el, "name", joints | virtual, "joint", where)
            self.groups[name] = g
        for g in self.groups.values():
            for sub in g.findall("group"):
                if sub.get("name") not in self.groups:
                    raise UnknownReference(
                        f"names subgroup '{sub.get('name')}', which the SRDF lacks", doc.path, doc.line(sub),
                        f"group '{g.get('name')}'",
                    )
        self.end_effectors = root.findall("end_effector")
        for ee in self.end_effectors:
            where = f"end_effector '{ee.get('name')}'"
            for attr in ("group", "parent_group"):
                if ee.get(attr) is not None and ee.get(attr) not in self.groups:
                    raise UnknownReference(f"names group '{ee.get(attr)}', which the SRDF lacks", doc.path,
                                           doc.line(ee), where)
            if ee.get("group") is None:
                raise HandDescriptionError("has no group", doc.path, doc.line(ee), where)
            if ee.get("parent_link") is not None:
                check(ee, "parent_link", links, "link", where)
        # A passive virtual joint (MoveIt's floating base) is no URDF joint: nothing for zee to hold.
        self.passive = {check(p, "name", joints | virtual, "joint", "passive_joint")
                        for p in root.findall("passive_joint")} - virtual
        self.disabled = {
            frozenset((check(d, "link1", links, "link", "disable_collisions"),
                       check(d, "link2", links, "link", "disable_collisions")))
            for d in root.findall("disable_collisions")
        }
        self.group_states: dict[str, dict[str, float]] = {}
        for gs in root.findall("group_state"):
            values = {}
            for j in gs.findall("joint"):
                name = check(j, "name", joints | virtual, "joint", f"group_state '{gs.get('name')}'")
                if name not in virtual:
                    values[name] = _float(j, "value", doc)
            self.group_states.setdefault(gs.get("name", ""), {}).update(values)

    def line(self, group: str) -> int | None:
        return self.doc.line(self.groups[group])

    @staticmethod
    def _is_chain(group: ET.Element) -> bool:
        return group.find("chain") is not None or group.find("link") is not None or group.find("joint") is not None

    def _branches(self, name: str, tree: KinTree) -> bool:
        """Whether a group's links lie on more than one path from the root: a hand's group, not a finger's."""
        links = self.group_links(name)
        if not links:
            return False
        deepest = max(links, key=lambda link: len(tree.ancestors(link)))
        path = {deepest, *tree.ancestors(deepest)}
        return any(link not in path for link in links)

    def group_links(self, name: str) -> list[str]:
        group = self.groups[name]
        links = [el.get("name", "") for el in group.findall("link")]
        links += [self.joint_child[el.get("name", "")] for el in group.findall("joint")
                  if el.get("name", "") in self.joint_child]
        for chain in group.findall("chain"):
            links += [chain.get("base_link", ""), chain.get("tip_link", "")]
        return links

    def group_joints(self, name: str, tree: KinTree) -> set[str]:
        """The joints a group moves, as MoveIt takes them: those it names, its links' parent joints, its chains'
        joints, and its subgroups'."""
        group = self.groups[name]
        joints = {el.get("name", "") for el in group.findall("joint")}
        joints |= {tree.parent[link][0] for el in group.findall("link") if (link := el.get("name", "")) in tree.parent}
        for chain in group.findall("chain"):
            above = set(tree.ancestors(chain.get("base_link", "")))
            joints |= {tree.parent[link][0] for link in tree.ancestors(chain.get("tip_link", ""))
                       if link not in above and link in tree.parent}
        for sub in group.findall("group"):
            joints |= self.group_joints(sub.get("name", ""), tree)
        return joints

    def end_effector_group(self, name: str) -> str:
        return next(ee.get("group", "") for ee in self.end_effectors if ee.get("name") == name)

    def group_chain(self, name: str, depth: Callable[[str], int]) -> tuple[str, str]:
        """(base link, tip link) of a finger group: its chain, or the extremes of its link/joint list."""
        group = self.groups[name]
        chain = group.find("chain")
        if chain is not None:
            return chain.get("base_link", ""), chain.get("tip_link", "")
        links = self.group_links(name)
        if len(links) < 2:
            raise HandDescriptionError(
                "a finger group needs a chain or at least two links", self.doc.path, self.line(name), f"group '{name}'"
            )
        ordered = sorted(links, key=depth)
        return ordered[0], ordered[-1]

    def _on_chain(self, group: str, chain: str, tree: KinTree) -> bool:
        """Whether every link of `group` lies on the chain group `chain` (a per-finger end effector sits on its
        finger: Shadow's `rh_fftip_ee` on `rh_first_finger`; an arm's hand group does not sit on the arm)."""
        if not self._is_chain(self.groups[chain]):
            return False
        base, tip = self._chain_spec(chain, tree).base, self._chain_spec(chain, tree).tip
        path = tree.ancestors(tip)
        on = path[:path.index(base) + 1] if base in path else []
        links = self.group_links(group)
        return bool(links) and all(link in on for link in links)

    def _chain_spec(self, name: str, tree: KinTree) -> ChainSpec:
        base, tip = self.group_chain(name, lambda link: len(tree.ancestors(link)))
        return ChainSpec(name, base, tip)

    # ------------------------------------------------------------------------------------ end effectors

    def _choose_without_end_effector(self, tree: KinTree) -> HandChoice:
        """Chain groups without subgroups are the fingers, except those that carry a hand below their tip: a
        MoveIt SRDF written for an arm (xArm7 + Ability hand) has only the arm's group, and an arm is no finger."""
        plain = [n for n, g in self.groups.items() if g.find("group") is None and self._is_chain(g)]
        hands = [n for n in plain if self._branches(n, tree)]  # MoveIt's `gripper` group of both jaws' joints
        chains = [self._chain_spec(n, tree) for n in plain if n not in hands]
        carriers = [c for c in chains if _carries_a_hand(tree, c.tip)]
        fingers = tuple(c for c in chains if c not in carriers)
        if fingers:
            why = f"no <end_effector>: the {len(fingers)} chain groups without subgroups are the fingers"
            if carriers:
                why += f" (not {', '.join(repr(c.name) for c in carriers)}: a hand hangs below its tip)"
            return HandChoice(fingers, None, None, None, why)
        if hands:
            inference = tree.infer(tree.common_ancestor(self.group_links(hands[0])))
            return HandChoice(inference.fingers, None, None, inference.palm,
                              f"no <end_effector>; the group '{hands[0]}' branches, a hand's: "
                              f"fingers inferred inside it (palm '{inference.palm}')",
                              inference.dropped, inference.bars)
        if carriers:
            start = max((c.tip for c in carriers), key=lambda link: len(tree.ancestors(link)))
            inference = tree.infer(start)
            names = ", ".join(repr(c.name) for c in carriers)
            return HandChoice(inference.fingers, None, start, inference.palm,
                              f"no <end_effector>; the chain groups {names} carry the hand (an arm or a wrist): "
                              f"fingers inferred below '{start}'", inference.dropped, inference.bars)
        inference = tree.infer()
        # An SRDF of no group at all is most often a xacro file of macros that nothing calls (franka_description's
        # franka_hand.srdf.xacro): say so, as its open state and disabled pairs are then missing too.
        what = ("no group at all (a file of xacro macros that nothing calls?)" if not self.groups
                else "no <end_effector> and no chain group")
        return HandChoice(inference.fingers, None, None, inference.palm,
                          f"{what}: fingers inferred from the URDF", inference.dropped, inference.bars)

    def choose(self, tree: KinTree, wanted: str | None = None) -> HandChoice:
        """The hand's fingers from this SRDF (see the module docstring)."""
        if not self.end_effectors:
            if wanted is not None:
                raise UnknownEndEffector(f"--end-effector {wanted}: {self.doc.path} has no <end_effector>")
            return self._choose_without_end_effector(tree)
        whole: list[tuple[ET.Element, HandChoice]] = []
        single: list[tuple[ET.Element, ChainSpec]] = []
        examined: list[str] = []
        for ee in self.end_effectors:
            name, group = ee.get("name", ""), ee.get("group", "")
            subgroups = [s.get("name", "") for s in self.groups[group].findall("group")]
            fingers: tuple[ChainSpec, ...] = ()
            palm: str | None = None
            dropped: tuple[tuple[str, str], ...] = ()
            bars: tuple[tuple[str, str], ...] = ()
            if subgroups:
                fingers = tuple(self._chain_spec(s, tree) for s in subgroups)
                how = f"its group '{group}' has {len(fingers)} finger subgroups"
            else:
                try:
                    inference = tree.infer(tree.common_ancestor(self.group_links(group) or [tree.root]))
                    fingers, palm, dropped, bars = inference.fingers, inference.palm, inference.dropped, inference.bars
                    how = f"fingers inferred inside its group '{group}' (palm '{palm}')"
                except NotAHand as exc:
                    how = f"its group '{group}' has no finger subgroups, and {exc.problem}"
            parent = ee.get("parent_group")
            if len(fingers) < 2 and parent is not None and self._on_chain(group, parent, tree):
                single.append((ee, self._chain_spec(parent, tree)))
                examined.append(f"'{name}': a per-finger end effector (finger '{parent}')")
                continue
            examined.append(f"'{name}': {how}")
            whole.append((ee, HandChoice(fingers, name, ee.get("parent_link"), palm, how, dropped, bars)))
        candidates = [(ee.get("name", ""), choice) for ee, choice in whole]
        if single:
            names = [ee.get("name", "") for ee, _ in single]
            union = HandChoice(tuple(f for _, f in single), None, None, None,
                               f"the per-finger end effectors {', '.join(names)} are the fingers of one hand")
            candidates += [(n, union) for n in names]
        if wanted is not None:
            chosen = next((c for n, c in candidates if n == wanted), None)
            if chosen is None:
                known = ", ".join(ee.get("name", "") for ee in self.end_effectors)
                raise UnknownEndEffector(f"--end-effector {wanted}: {self.doc.path} has no such end effector "
                                         f"(it has {known})")
            return _because(chosen, "chosen with --end-effector")
        # Most fingers first; a whole-hand end effector before the per-finger ones; then document order.
        ranked = sorted(range(len(candidates)),
                        key=lambda i: (-len(candidates[i][1].fingers), candidates[i][1].end_effector is None, i))
        best = candidates[ranked[0]][1] if ranked else None
        if best is None or len(best.fingers) < 1:
            raise NoFingers(f"no fingers: examined end effectors {'; '.join(examined)}", self.doc.path)
        others = len({id(c) for _, c in candidates}) - 1
        return _because(best, f"the most fingers of {others + 1} candidates" if others else "the only candidate")


def _carries_a_hand(tree: KinTree, link: str) -> bool:
    """Whether a hand (two or more moving chains towards geometry) hangs below `link`."""
    try:
        tree.infer(link)
    except NotAHand:
        return False
    except SeveralHands:  # hands, even
        pass
    return True


def _because(choice: HandChoice, why: str) -> HandChoice:
    return dataclasses.replace(choice, reason=f"{why}: {choice.reason}")
