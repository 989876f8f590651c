"""How a hand's custom definitions persist: the definition file, and a journal of the ones defined since.

`<hand>.actions.yaml` is what a user reads and edits. Rewriting it for every `rpc/define` would cost the size
of all definitions, so a define appends one record to `<hand>.actions.yaml.journal` instead, and the file is
rewritten (atomically, the journal folded in and removed) only when the whole set changes otherwise: a
replace, an undefine, or the next start.

Crash safety (a kill -9 at any moment leaves the old or the new set): each journal line is
`<crc32 hex> <JSON>\n`, and a line counts only when it is whole and its checksum matches, so an append cut
short is no append. The first line names the file the journal extends by its SHA-256: once the file has been
rewritten (the journal folded in, or an action replaced or removed) the journal no longer matches it and is
ignored, so nothing is applied twice; where the new set is the file as it stands, removing the journal is the
change.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import zlib
from collections.abc import Sequence
from pathlib import Path

import msgspec

from schemas.custom import Definition, DefinitionFile
from zee.catalog.files import CatalogFileError, parse_structured, read_structured, to_yaml, write_atomic
from zee.model.limits import check_file_size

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


class JournalHeader(msgspec.Struct, forbid_unknown_fields=True):
    """The journal's first record: the definition file (its name and SHA-256) its definitions extend."""

    extends: str
    sha256: str
    version: int = 1


_HEADER = msgspec.json.Decoder(JournalHeader)
_DEFINITION: msgspec.json.Decoder[Definition] = msgspec.json.Decoder(Definition)


def _record(payload: bytes) -> bytes:
    return b"%08x %s\n" % (zlib.crc32(payload), payload)


def _payload(line: bytes) -> bytes | None:
    """The payload of one journal line, or None when its checksum does not match (a damaged line)."""
    crc, _, payload = line.partition(b" ")
    try:
        return payload if len(crc) == 8 and int(crc, 16) == zlib.crc32(payload) else None
    except ValueError:
        return None


def _sha256(data: bytes | None) -> str:
    return hashlib.sha256(data or b"").hexdigest()


class DefinitionStore:
    """The definitions of one hand on disk: `load` them, `append` one, `rewrite` them all."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.journal = path.with_name(path.name + ".journal")
        self.journaled = 0  # definitions in the journal that extend the file as it is
        self._file_sha256 = _sha256(None)  # of the file as last read or written (no file: of nothing)
        self._journal_bytes = 0  # length of the journal's valid records; 0: no journal extends the file

    def exists(self) -> bool:
        return self.path.is_file() or self.journal.is_file()

    def load(self) -> list[Definition]:
        """The file's definitions, then those journaled since it was written. CatalogFileError for a bad file."""
        check_file_size(self.path)
        try:
            raw: bytes | None = self.path.read_bytes()
        except FileNotFoundError:
            raw = None
        except OSError as exc:
            raise CatalogFileError(f"cannot read: {exc.strerror}", self.path) from None
        definitions = [] if raw is None else list(parse_structured(raw, self.path, DefinitionFile).actions)
        self._file_sha256 = _sha256(raw)
        return definitions + self._read_journal(definitions)

    def _read_journal(self, in_file: Sequence[Definition]) -> list[Definition]:
        self.journaled, self._journal_bytes = 0, 0
        check_file_size(self.journal)
        try:
            lines = self.journal.read_bytes().split(b"\n")[:-1]  # after the last newline: an append cut short
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise CatalogFileError(f"cannot read: {exc.strerror}", self.journal) from None
        records: list[bytes] = []
        for number, line in enumerate(lines, 1):
            payload = _payload(line)
            if payload is None:
                log.warning("%s: line %d is damaged: it and any after it are ignored", self.journal, number)
                break
            records.append(payload)
        if not records:
            return []
        try:
            header = _HEADER.decode(records[0])
            definitions = [_DEFINITION.decode(r) for r in records[1:]]
        except (msgspec.ValidationError, msgspec.DecodeError) as exc:
            raise CatalogFileError(f"invalid journal record: {exc}", self.journal) from None
        if (header.extends, header.sha256) != (self.path.name, self._file_sha256):
            known = {d.name for d in in_file}  # folded into the file already, or the file was edited since
            lost = [d.name for d in definitions if d.name not in known]
            if lost:
                log.warning("%s extends another version of %s (edited since?): not loaded: %s", self.journal,
                            self.path.name, ", ".join(lost))
            return []
        self.journaled = len(definitions)
        self._journal_bytes = sum(len(r) + 10 for r in records)  # 8 hex digits, a space, a newline
        return definitions

    def append(self, definition: Definition) -> None:
        """Persist one more definition (durably, before returning); on failure the stored set is unchanged."""
        data = _record(msgspec.json.encode(definition))
        if self._journal_bytes == 0:  # a new journal, over any that no longer extends the file
            data = _record(msgspec.json.encode(JournalHeader(self.path.name, self._file_sha256))) + data
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.journal, os.O_WRONLY | os.O_CREAT, 0o666)  # the mode follows the umask
        try:
            os.ftruncate(fd, self._journal_bytes)  # drops an append cut short or a journal of another file
            view, offset = memoryview(data), self._journal_bytes
            while view:
                written = os.pwrite(fd, view, offset)
                view, offset = view[written:], offset + written
            os.fsync(fd)
        except BaseException:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, self._journal_bytes)
            raise
        finally:
            os.close(fd)
        self._journal_bytes += len(data)
        self.journaled += 1

    def rewrite(self, text: str) -> None:
        """Make `text` (a whole definition file) the stored set: the file replaced atomically, no journal."""
        sha256 = _sha256(text.encode())
        if sha256 == self._file_sha256 and self.path.is_file():
            # The file already says it (an undefine of journaled actions only): a journal left behind would
            # still match it, so removing the journal is the change, and it must happen.
            self.journal.unlink(missing_ok=True)
        else:
            write_atomic(self.path, text)
            with contextlib.suppress(OSError):  # a journal left behind no longer matches the file: ignored
                self.journal.unlink(missing_ok=True)
        self._file_sha256 = sha256
        self.journaled, self._journal_bytes = 0, 0
