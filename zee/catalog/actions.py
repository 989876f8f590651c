"""Actions by name: finding the one a goal or a definition names, and resolving custom definitions.

Used by the extractor (to validate definitions and publish resolved custom actions) and by the commander (to
find the action a goal names), so both read names, elements and targets the same way.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from schemas import AnyAction, HandInfo
from schemas.catalog import Composed, Generic, InnerAction, SingleJointMultipleTips, Timed, TimedStep
from schemas.custom import ComposedDefinition, Definition, GenericDefinition, TimedDefinition
from schemas.messages import ErrorCode
from zee.errors import RpcError


class ActionIndex:
    """The actions of one catalog by name; `resolve` checks a goal's (or definition's) elements."""

    def __init__(self, hand: str, actions: Iterable[AnyAction]) -> None:
        self.hand = hand
        self.by_name: dict[str, list[AnyAction]] = {}
        for action in actions:
            self.by_name.setdefault(action.name, []).append(action)

    def resolve(self, name: str, elements: Sequence[str]) -> AnyAction:
        candidates = self.by_name.get(name)
        if not candidates:
            known = ", ".join(sorted(self.by_name)) or "none"
            raise RpcError(ErrorCode.UNKNOWN_ACTION, f"hand {self.hand} has no action '{name}' (known: {known})")
        if not elements and len(candidates) == 1:
            return candidates[0]
        wanted = sorted(elements)
        for action in candidates:
            if sorted(action.elements) == wanted:
                return action
        options = "; ".join(" ".join(a.elements) or "(none)" for a in candidates)
        raise RpcError(
            ErrorCode.UNKNOWN_ELEMENT,
            f"'{name}' has no instance for elements [{' '.join(elements)}] (choose one of: {options})",
        )


def fingers_of(action: AnyAction) -> list[str]:
    return action.fingers if isinstance(action, SingleJointMultipleTips) else action.elements


class Resolver:
    """Validates custom definitions against a hand model and its primitives, and resolves them.

    It keeps every action resolved so far by name, so `add` checks one new definition at a cost independent
    of how many exist; `resolve` takes a whole file, whose definitions may refer to later ones.
    """

    def __init__(self, info: HandInfo, primitives: Sequence[AnyAction]) -> None:
        self.info = info
        self.primitives = list(primitives)
        self.joints = {j.name: j for j in info.joints if j.name in set(info.actuated)}
        self.order = {name: i for i, name in enumerate(info.actuated)}
        self.fingers = {f.name for f in info.fingers}
        self.index = ActionIndex(info.hand, self.primitives)

    def resolve(self, definitions: Sequence[Definition]) -> list[AnyAction]:
        """The resolved custom actions, in definition order; RpcError naming the first problem.

        Checks them against the primitives only and keeps nothing: `adopt` makes them known to `add`.
        """
        names = [d.name for d in definitions]
        taken = {a.name for a in self.primitives}
        for i, name in enumerate(names):
            if name in taken or name in names[:i]:
                raise RpcError(ErrorCode.EXISTS, f"an action named '{name}' already exists")
        by_name = {d.name: d for d in definitions}
        resolved: dict[str, AnyAction] = {}
        index = ActionIndex(self.info.hand, self.primitives)

        for root in definitions:  # depth first, without recursion: a file may chain thousands of definitions
            path = [root.name]
            stack = [(root, iter(_references(root)))]
            while stack and root.name not in resolved:
                definition, dependencies = stack[-1]
                dependency = next(dependencies, None)
                if dependency is None:
                    resolved[definition.name] = self._resolve_one(definition, index)
                    index.by_name[definition.name] = [resolved[definition.name]]
                    stack.pop()
                    path.pop()
                elif dependency in path:
                    raise _cycle([*path[path.index(dependency):], dependency])
                elif dependency in by_name and dependency not in resolved:
                    stack.append((by_name[dependency], iter(_references(by_name[dependency]))))
                    path.append(dependency)
        return [resolved[name] for name in names]

    def adopt(self, actions: Iterable[AnyAction]) -> None:
        """Make resolved custom actions known to `add` (by name, as goals and definitions refer to them)."""
        for action in actions:
            self.index.by_name[action.name] = [action]

    def add(self, definition: Definition) -> AnyAction:
        """Resolve one new definition against the primitives and every adopted action (not adopted itself)."""
        if definition.name in self.index.by_name:
            raise RpcError(ErrorCode.EXISTS, f"an action named '{definition.name}' already exists")
        if definition.name in _references(definition):
            raise _cycle([definition.name, definition.name])
        return self._resolve_one(definition, self.index)

    # ------------------------------------------------------------------------------------------ one

    def _resolve_one(self, definition: Definition, index: ActionIndex) -> AnyAction:
        match definition:
            case GenericDefinition():
                return self._generic(definition)
            case ComposedDefinition():
                return self._composed(definition, index)
            case TimedDefinition():
                return self._timed(definition, index)
        raise AssertionError(definition)

    def _sorted(self, targets: dict[str, float]) -> dict[str, float]:
        return {j: targets[j] for j in sorted(targets, key=self.order.__getitem__)}

    def _generic(self, definition: GenericDefinition) -> Generic:
        for joint, value in definition.targets.items():
            if joint not in self.joints:
                raise RpcError(ErrorCode.UNKNOWN_ELEMENT, f"'{definition.name}': hand {self.info.hand} has no "
                               f"actuated joint '{joint}'")
            limits = self.joints[joint]
            if not limits.lower <= value <= limits.upper:
                raise RpcError(ErrorCode.OUT_OF_RANGE, f"'{definition.name}': {joint}={value} is outside "
                               f"[{limits.lower}, {limits.upper}]")
        unknown = [e for e in definition.elements if e not in self.fingers]
        if unknown:
            raise RpcError(ErrorCode.UNKNOWN_ELEMENT, f"'{definition.name}': no finger {', '.join(unknown)}")
        # Elements stay as given (often none): a goal names a generic action by its name alone.
        return Generic(definition.name, sorted(definition.elements), self._sorted(dict(definition.targets)))

    def _composed(self, definition: ComposedDefinition, index: ActionIndex) -> Composed:
        displacement: dict[str, float] = {}
        owner: dict[str, str] = {}
        fingers: set[str] = set()
        for inner in definition.inner:
            action = self._inner(definition.name, inner.action, inner.elements, index)
            fingers.update(fingers_of(action))
            label = f"{inner.action}[{' '.join(inner.elements)}]"
            for joint, value in action.targets.items():
                if definition.independent and joint in owner:
                    raise RpcError(ErrorCode.BAD_REQUEST, f"'{definition.name}' is independent but {owner[joint]} "
                                   f"and {label} both set joint '{joint}'")
                owner.setdefault(joint, label)
                opened = self.joints[joint].open
                displacement[joint] = displacement.get(joint, 0.0) + inner.weight * (value - opened)
        targets = {}
        for joint, moved in displacement.items():
            limits = self.joints[joint]
            targets[joint] = min(max(limits.open + moved, limits.lower), limits.upper)
        inners = [InnerAction(i.action, list(i.elements), i.weight) for i in definition.inner]
        return Composed(definition.name, sorted(fingers), self._sorted(targets), definition.independent, inners)

    def _timed(self, definition: TimedDefinition, index: ActionIndex) -> Timed:
        pose: dict[str, float] = {}
        fingers: set[str] = set()
        for step in definition.steps:
            action = self._inner(definition.name, step.action, step.elements, index)
            if isinstance(action, Timed):
                raise RpcError(ErrorCode.BAD_REQUEST, f"'{definition.name}': a timed action cannot contain the "
                               f"timed action '{action.name}'")
            fingers.update(fingers_of(action))
            for joint, value in action.targets.items():
                opened = self.joints[joint].open
                pose[joint] = opened + step.closure / 100.0 * (value - opened)
        steps = [TimedStep(s.action, list(s.elements), s.closure, s.wait_before, s.wait_after)
                 for s in definition.steps]
        return Timed(definition.name, sorted(fingers), self._sorted(pose), steps)

    @staticmethod
    def _inner(outer: str, name: str, elements: Sequence[str], index: ActionIndex) -> AnyAction:
        try:
            return index.resolve(name, elements)
        except RpcError as exc:
            raise RpcError(exc.code, f"'{outer}': {exc.message}") from None


def _cycle(path: Sequence[str]) -> RpcError:
    return RpcError(ErrorCode.BAD_REQUEST, f"definitions form a cycle: {' -> '.join(path)}")


def _references(definition: Definition) -> list[str]:
    if isinstance(definition, ComposedDefinition):
        return [i.action for i in definition.inner]
    if isinstance(definition, TimedDefinition):
        return [s.action for s in definition.steps]
    return []


def definition_of(action: AnyAction) -> Definition:
    """The definition a resolved custom action came from (for writing definition files back)."""
    match action:
        case Composed():
            return ComposedDefinition(action.name, list(action.inner), action.independent)
        case Generic():
            return GenericDefinition(action.name, dict(action.targets), list(action.elements))
        case Timed():
            return TimedDefinition(action.name, list(action.steps))
    raise ValueError(f"'{action.name}' is a primitive, not a custom action")
