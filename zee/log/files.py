"""Log files on disk: the names the recorder gives them, finding them, pruning the oldest to a budget."""

from __future__ import annotations

import contextlib
import itertools
import re
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path

from zee.errors import ZeeError


class LogError(ZeeError):
    """A log cannot be used: missing, not MCAP, or without what was asked (e.g. an unknown hand)."""

    code = "bad_log"


# The names the recorder gives its logs (default_file_name, free_path, rotated parts): the files pruning may delete.
_OWN_LOG_NAME = re.compile(r"zee-\d{8}-\d{6}(-\d+)?(_\d{3,})?\.mcap")


def prune_logs(directory: Path, budget_bytes: int, current: Path, own: Sequence[Path] = ()) -> list[Path]:
    """Delete the oldest (by modification time) logs of ``directory`` until they total at most ``budget_bytes``;
    returns the deleted files. Counted and deletable: the files named as the recorder names them
    (``zee-YYYYmmdd-HHMMSS*.mcap``) and the files of ``own`` (parts this recorder wrote under another name);
    ``current``, the file being written, counts but is never deleted. Other files are left alone.
    """
    current = current.resolve()
    mine = {p.resolve() for p in own} | {current}
    logs: list[tuple[float, Path, int]] = []
    for p in directory.glob("*.mcap"):
        if not (_OWN_LOG_NAME.fullmatch(p.name) or p.resolve() in mine):
            continue
        try:
            st = p.stat()
        except OSError:
            continue  # deleted meanwhile
        logs.append((st.st_mtime, p, st.st_size))
    total = sum(size for _, _, size in logs)
    deleted: list[Path] = []
    for _, p, size in sorted(logs):
        if total <= budget_bytes:
            break
        if p.resolve() == current:
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            deleted.append(p)
        total -= size
    return deleted


def default_file_name(now: datetime | None = None) -> str:
    """``zee-YYYYmmdd-HHMMSS.mcap`` in UTC."""
    return f"zee-{(now or datetime.now(UTC)).strftime('%Y%m%d-%H%M%S')}.mcap"


def free_path(path: Path) -> Path:
    """``path``, or ``<stem>-2``, ``-3``, ... if taken (a log is never overwritten)."""
    if not path.exists():
        return path
    for n in itertools.count(2):
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        if not candidate.exists():
            return candidate
    raise AssertionError("unreachable")


def log_files(paths: Iterable[str | Path]) -> list[Path]:
    """Expand directories to their ``*.mcap`` files (sorted, so rotated parts follow their first file)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise LogError(f"no .mcap files in {p}")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise LogError(f"no such log: {p}")
    if not out:
        raise LogError("no log given")
    return out
