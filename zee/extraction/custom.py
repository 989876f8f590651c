"""A hand's catalog as served: its extracted primitives plus the custom actions of its definitions.

The definition file (`<hand>.actions.yaml` next to the catalog, with the journal of later defines:
zee.catalog.definitions) is the source of truth for custom actions. A new definition is validated
against the primitives and the existing definitions before anything changes; only then is it persisted and the
catalog extended. A file that does not validate is reported and left untouched. Defining costs the same with 3
or 3000 definitions: the new one alone is resolved, appended to the journal, and encoded; the catalog's msgpack
is the kept encoding of every action with the new one's appended, not an encoding of them all again.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import msgspec

from schemas import ActionCatalog, AnyAction, HandInfo
from schemas.custom import Definition
from schemas.messages import MSGPACK_ENCODER, ErrorCode
from zee.catalog.actions import Resolver, definition_of
from zee.catalog.definitions import (
    DefinitionStore,
    definition_yaml,
    definitions_path,
    definitions_text,
    read_definitions,
    write_definitions,
)
from zee.catalog.files import CatalogFileError
from zee.errors import LimitExceeded, RpcError
from zee.model.limits import DEFINITIONS

__all__ = ["EncodedCatalog", "HandActions", "definition_yaml", "definitions_path", "definitions_text",
           "read_definitions", "write_definitions"]

log = logging.getLogger("zee.extractor")


class EncodedCatalog:
    """A catalog's msgpack, kept and extended: encoding it again, with actions appended, costs one copy of
    its bytes rather than an encoding of every action (3000 actions: 0.1 ms instead of 1.6)."""

    def __init__(self, catalog: ActionCatalog) -> None:
        # The bytes around the action list: where two encodings with one-byte stand-ins for it differ.
        one, other = (MSGPACK_ENCODER.encode(msgspec.structs.replace(catalog, actions=msgspec.Raw(stand_in)))
                      for stand_in in (b"\xc0", b"\xc2"))
        at = next(i for i, (a, b) in enumerate(zip(one, other, strict=True)) if a != b)
        self._head, self._tail = one[:at], one[at + 1:]
        self.count = 0
        self._body = bytearray()
        self.extend(catalog.actions)

    def extend(self, actions: Iterable[AnyAction]) -> None:
        for action in actions:
            self._body += MSGPACK_ENCODER.encode(action)
            self.count += 1

    def __bytes__(self) -> bytes:
        n = self.count
        header = bytes([0x90 | n]) if n < 16 else b"\xdc" + n.to_bytes(2, "big") if n < 1 << 16 \
            else b"\xdd" + n.to_bytes(4, "big")
        return b"".join((self._head, header, self._body, self._tail))


class HandActions:
    def __init__(self, info: HandInfo, primitives: ActionCatalog, path: Path | None = None) -> None:
        self.primitives = primitives
        self.resolver = Resolver(info, primitives.actions)
        self.path = path
        self.store = None if path is None else DefinitionStore(path)
        self.definitions: list[Definition] = []
        self.custom: list[AnyAction] = []
        self.file_error: str | None = None
        if self.store is not None and self.store.exists():
            try:
                definitions = self.store.load()
                DEFINITIONS.check(len(definitions), path)
                self.custom = self.resolver.resolve(definitions)
                self.definitions = definitions
            except (CatalogFileError, LimitExceeded, RpcError) as exc:
                self.file_error = f"{path}: {exc}"
                log.error("%s: custom actions not loaded: %s", info.hand, self.file_error)
        self.resolver.adopt(self.custom)
        self._fragments = [definition_yaml(d) for d in self.definitions]
        self._encoded = EncodedCatalog(self.catalog())
        self.compact()  # what the last run journaled

    def compact(self) -> None:
        """Fold the journal into the definition file, so that the file alone says it all again."""
        if self.store is None or not self.store.journaled or self.file_error is not None:
            return
        try:
            self.store.rewrite(definitions_text(self._fragments))
        except OSError as exc:  # the journal still holds them, and later defines extend it
            log.warning("%s: could not rewrite %s: %s", self.primitives.hand, self.path, exc)

    def catalog(self) -> ActionCatalog:
        p = self.primitives
        return msgspec.structs.replace(p, actions=[*p.actions, *self.custom])  # keeps every extraction field

    def catalog_msgpack(self) -> bytes:
        """`catalog()` encoded as msgpack, byte for byte, from the kept encoding of its actions."""
        return bytes(self._encoded)

    def define(self, definition: Definition, replace: bool = False) -> AnyAction:
        """Add one definition (validated against the others), persist it, and return it resolved. With
        ``replace``, a custom action of the same name is replaced in place (the actions built on it are
        validated again)."""
        if self.file_error is not None:
            raise RpcError(ErrorCode.BAD_REQUEST, f"fix the definition file first: {self.file_error}")
        if replace:
            at = next((i for i, d in enumerate(self.definitions) if d.name == definition.name), None)
            if at is not None:
                definitions, fragments = list(self.definitions), list(self._fragments)
                definitions[at], fragments[at] = definition, definition_yaml(definition)
                return self._rewrite(definitions, fragments, self.resolver.resolve(definitions))[at]
        try:
            DEFINITIONS.check(len(self.definitions) + 1)
        except LimitExceeded as exc:
            raise RpcError(ErrorCode.LIMIT_EXCEEDED, f"hand {self.primitives.hand}: {exc.problem}") from None
        action = self.resolver.add(definition)  # raises before anything changes
        fragment = definition_yaml(definition)
        if self.store is not None:
            with self._persisting():
                self.store.append(definition)
        self.definitions.append(definition)
        self.custom.append(action)
        self._fragments.append(fragment)
        self._encoded.extend([action])
        self.resolver.adopt([action])
        return action

    def undefine(self, name: str) -> None:
        """Remove the custom action ``name``; refused (nothing changes) while another one is built on it."""
        if self.file_error is not None:
            raise RpcError(ErrorCode.BAD_REQUEST, f"fix the definition file first: {self.file_error}")
        at = next((i for i, d in enumerate(self.definitions) if d.name == name), None)
        if at is None:
            if any(a.name == name for a in self.primitives.actions):
                raise RpcError(ErrorCode.BAD_REQUEST, f"'{name}' is a primitive action: only custom ones can go")
            known = ", ".join(d.name for d in self.definitions) or "none"
            raise RpcError(ErrorCode.UNKNOWN_ACTION, f"no custom action '{name}' (custom: {known})")
        definitions = [*self.definitions[:at], *self.definitions[at + 1:]]
        try:
            custom = self.resolver.resolve(definitions)
        except RpcError as exc:
            raise RpcError(ErrorCode.BAD_REQUEST, f"cannot undefine '{name}': {exc.message}") from None
        self._rewrite(definitions, [*self._fragments[:at], *self._fragments[at + 1:]], custom)

    def _rewrite(self, definitions: list[Definition], fragments: list[str],
                 custom: list[AnyAction]) -> list[AnyAction]:
        """Make ``definitions`` (with their YAML ``fragments``, resolved again as a whole file is: ``custom``)
        the whole list (a replace, an undefine), persisted as a whole file; nothing changed if that fails."""
        if self.store is not None:
            with self._persisting():
                self.store.rewrite(definitions_text(fragments))
        resolver = Resolver(self.resolver.info, self.primitives.actions)
        resolver.adopt(custom)
        self.resolver, self.definitions, self.custom, self._fragments = resolver, definitions, custom, fragments
        self._encoded = EncodedCatalog(self.catalog())
        return custom

    @contextmanager
    def _persisting(self) -> Iterator[None]:
        """A failed write (a full disk, a read-only directory) as a reply that says so; nothing changed."""
        try:
            yield
        except OSError as exc:
            raise RpcError(ErrorCode.INTERNAL, f"hand {self.primitives.hand}: cannot write "
                           f"{exc.filename or self.path}: {exc.strerror or exc}; nothing changed") from None

    def describe(self, name: str, elements: Sequence[str] | None) -> list[AnyAction]:
        wanted = None if elements is None else sorted(elements)
        return [a for a in self.catalog().actions
                if a.name == name and (wanted is None or sorted(a.elements) == wanted)]

    def round_trip(self) -> list[Definition]:
        """The definitions as the catalog holds them (what a definition file written now would contain)."""
        return [definition_of(a) for a in self.custom]
