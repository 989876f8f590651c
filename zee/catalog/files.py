"""Catalog files: one human-readable YAML per hand plus the same catalog as JSON.

Both are written atomically (temporary file + rename), with a stable key order, and floats written as their
shortest round-trip representation, so reading a written catalog gives back an equal catalog, bit for bit.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import yaml

from schemas import ActionCatalog
from zee.errors import HandDescriptionError
from zee.model.limits import check_file_size

T = TypeVar("T")
_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class CatalogFileError(HandDescriptionError):
    code = "bad_catalog"


def to_yaml(value: Any) -> str:
    # Flow style for leaf lists keeps vectors on one line: `point: [0.01, 0.0, 0.12]`.
    return yaml.dump(
        msgspec.to_builtins(value), Dumper=_Dumper, sort_keys=False, default_flow_style=None, allow_unicode=True,
        width=120,
    )


def to_json(value: Any) -> bytes:
    return msgspec.json.format(msgspec.json.encode(value), indent=2) + b"\n"


def _umask() -> int:
    """The process's umask, read without changing it where Linux tells it (os.umask sets it, for every thread)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write `data` to `path` so that readers see either the old file or the whole new one. The file's mode
    follows the umask, as for any file the user creates (a temporary file would be 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def catalog_paths(directory: Path, hand: str) -> tuple[Path, Path]:
    return directory / f"{hand}.catalog.yaml", directory / f"{hand}.catalog.json"


def write_catalog(catalog: ActionCatalog, directory: Path) -> tuple[Path, Path]:
    yaml_path, json_path = catalog_paths(directory, catalog.hand)
    yaml_text, json_bytes = to_yaml(catalog), to_json(catalog)  # encode both before touching any file
    write_atomic(yaml_path, yaml_text)
    write_atomic(json_path, json_bytes)
    return yaml_path, json_path


def read_structured(path: Path, type_: type[T]) -> T:
    """Read a YAML or JSON file (by extension) into `type_`, validating it; typed error on any problem."""
    check_file_size(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CatalogFileError(f"cannot read: {exc.strerror}", path) from None
    return parse_structured(raw, path, type_)


def parse_structured(raw: bytes, path: Path, type_: type[T]) -> T:
    """`raw`, the content of `path` (YAML or JSON by its extension), decoded into `type_`; typed error."""
    try:
        if path.suffix == ".json":
            return msgspec.json.decode(raw, type=type_)
        return msgspec.convert(yaml.load(raw, Loader=_Loader), type_)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise CatalogFileError(f"YAML syntax error: {exc}", path, mark.line + 1 if mark else None) from None
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise CatalogFileError(f"invalid content: {exc}", path) from None


def read_catalog(path: Path) -> ActionCatalog:
    return read_structured(path, ActionCatalog)
