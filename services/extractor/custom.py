"""A hand's catalog as served: its extracted primitives plus the custom actions of its definition file.

The definition file (`<hand>.actions.yaml` next to the catalog) is the source of truth for custom actions.
A new definition is validated against the primitives and the existing definitions before anything changes;
only then is the file rewritten (atomically) and the catalog rebuilt. A file that does not validate is reported
and left untouched. Defining costs the same with 3 or 3000 definitions: the new one alone is resolved, and the
file is written from each definition's YAML text, kept since it was read or defined.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import msgspec

from schemas import ActionCatalog, AnyAction, HandInfo
from schemas.custom import Definition, DefinitionFile
from schemas.messages import ErrorCode
from zee.actions import Resolver, definition_of
from zee.catalog_io import CatalogFileError, read_structured, to_yaml, write_atomic
from zee.errors import LimitExceeded, RpcError
from zee.limits import DEFINITIONS

log = logging.getLogger("zee.extractor")


def definitions_path(directory: Path, hand: str) -> Path:
    return directory / f"{hand}.actions.yaml"


def write_definitions(path: Path, definitions: Sequence[Definition]) -> None:
    write_atomic(path, to_yaml(DefinitionFile(list(definitions))))


def definition_yaml(definition: Definition) -> str:
    """One definition as it stands in a definition file's `actions:` list."""
    return to_yaml([definition])


def definitions_text(fragments: Sequence[str]) -> str:
    """A whole definition file from `definition_yaml` fragments: the same text as `write_definitions` writes."""
    if not fragments:
        return to_yaml(DefinitionFile())
    return "actions:\n" + "".join(fragments) + f"version: {DefinitionFile().version}\n"


def read_definitions(path: Path) -> list[Definition]:
    return list(read_structured(path, DefinitionFile).actions)


class HandActions:
    def __init__(self, info: HandInfo, primitives: ActionCatalog, path: Path | None = None) -> None:
        self.primitives = primitives
        self.resolver = Resolver(info, primitives.actions)
        self.path = path
        self.definitions: list[Definition] = []
        self.custom: list[AnyAction] = []
        self.file_error: str | None = None
        if path is not None and path.is_file():
            try:
                definitions = read_definitions(path)
                DEFINITIONS.check(len(definitions), path)
                self.custom = self.resolver.resolve(definitions)
                self.definitions = definitions
            except (CatalogFileError, LimitExceeded, RpcError) as exc:
                self.file_error = f"{path}: {exc}"
                log.error("%s: custom actions not loaded: %s", info.hand, self.file_error)
        self.resolver.adopt(self.custom)
        self._fragments = [definition_yaml(d) for d in self.definitions]

    def catalog(self) -> ActionCatalog:
        p = self.primitives
        return msgspec.structs.replace(p, actions=[*p.actions, *self.custom])  # keeps every extraction field

    def define(self, definition: Definition, replace: bool = False) -> AnyAction:
        """Add one definition (validated against the others), persist it, and return it resolved. With
        ``replace``, a custom action of the same name is replaced in place (the actions built on it are
        validated again)."""
        if self.file_error is not None:
            raise RpcError(ErrorCode.BAD_REQUEST, f"fix the definition file first: {self.file_error}")
        names = [d.name for d in self.definitions]
        if replace and definition.name in names:
            at = names.index(definition.name)
            return self._rewrite([*self.definitions[:at], definition, *self.definitions[at + 1:]])[at]
        try:
            DEFINITIONS.check(len(self.definitions) + 1)
        except LimitExceeded as exc:
            raise RpcError(ErrorCode.LIMIT_EXCEEDED, f"hand {self.primitives.hand}: {exc.problem}") from None
        action = self.resolver.add(definition)  # raises before anything changes
        fragment = definition_yaml(definition)
        if self.path is not None:
            write_atomic(self.path, definitions_text([*self._fragments, fragment]))
        self.definitions.append(definition)
        self.custom.append(action)
        self._fragments.append(fragment)
        self.resolver.adopt([action])
        return action

    def undefine(self, name: str) -> None:
        """Remove the custom action ``name``; refused (nothing changes) while another one is built on it."""
        if self.file_error is not None:
            raise RpcError(ErrorCode.BAD_REQUEST, f"fix the definition file first: {self.file_error}")
        if name not in {d.name for d in self.definitions}:
            if any(a.name == name for a in self.primitives.actions):
                raise RpcError(ErrorCode.BAD_REQUEST, f"'{name}' is a primitive action: only custom ones can go")
            known = ", ".join(d.name for d in self.definitions) or "none"
            raise RpcError(ErrorCode.UNKNOWN_ACTION, f"no custom action '{name}' (custom: {known})")
        try:
            self._rewrite([d for d in self.definitions if d.name != name])
        except RpcError as exc:
            raise RpcError(ErrorCode.BAD_REQUEST, f"cannot undefine '{name}': {exc.message}") from None

    def _rewrite(self, definitions: list[Definition]) -> list[AnyAction]:
        """Make ``definitions`` the whole list (a replace, an undefine): all resolved again, as a file is,
        and nothing changed if one fails; then persisted atomically."""
        custom = self.resolver.resolve(definitions)
        fragments = [definition_yaml(d) for d in definitions]
        if self.path is not None:
            write_atomic(self.path, definitions_text(fragments))
        resolver = Resolver(self.resolver.info, self.primitives.actions)
        resolver.adopt(custom)
        self.resolver, self.definitions, self.custom, self._fragments = resolver, definitions, custom, fragments
        return custom

    def describe(self, name: str, elements: Sequence[str] | None) -> list[AnyAction]:
        wanted = None if elements is None else sorted(elements)
        return [a for a in self.catalog().actions
                if a.name == name and (wanted is None or sorted(a.elements) == wanted)]

    def round_trip(self) -> list[Definition]:
        """The definitions as the catalog holds them (what a definition file written now would contain)."""
        return [definition_of(a) for a in self.custom]
