"""xacro expansion for URDF and SRDF files, with `NAME:=VALUE` arguments and `$(find NAME)` without ROS.

xacro (pinned) resolves `$(find NAME)` through `ament_index_python`, which needs a ROS installation. zee
swaps xacro's one resolver function for its own `PackageIndex` while a file expands (xacro keeps its state
in module globals, so expansions are serialised by a lock). The files' `<xacro:arg>` defaults apply to every
argument not given.
"""

from __future__ import annotations

import re
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from zee.errors import HandDescriptionError, XmlSyntaxError, ZeeError
from zee.model import limits
from zee.model.packages import PackageIndex, UnresolvedPackage

_LOCK = threading.Lock()
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class BadXacroArgument(ZeeError):
    """A `--xacro-arg` that is not `NAME:=VALUE`, or names an argument no expanded file declares."""

    code = "bad_xacro_arg"


def is_xacro(path: Path) -> bool:
    return path.suffix == ".xacro"


def parse_xacro_args(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """`["prefix:=rh_", ...]` as a mapping; BadXacroArgument for anything else."""
    args: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition(":=")
        if not sep or not _NAME.fullmatch(name):
            raise BadXacroArgument(f"--xacro-arg {item!r}: expected NAME:=VALUE (e.g. prefix:=rh_)")
        args[name] = value
    return args


class _Arguments(dict[str, str]):
    """xacro's argument table; remembers every name a `<xacro:arg>` asks about (the declared ones)."""

    def __init__(self, given: Mapping[str, str]) -> None:
        super().__init__(given)
        self.declared: set[str] = set()

    def __contains__(self, name: object) -> bool:
        if isinstance(name, str):
            self.declared.add(name)
        return super().__contains__(name)


def _line_of(path: Path, needle: str) -> int | None:
    try:
        for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if needle in text:
                return number
    except (OSError, UnicodeDecodeError):
        pass
    return None


@contextmanager
def _find_through(packages: PackageIndex, top: Path) -> Iterator[None]:
    """`$(find NAME)` through `packages`, searching around the including file and then around `top`."""
    import xacro
    from xacro import substitution_args

    def find(name: str) -> str:
        current = Path(xacro.filestack[-1]) if xacro.filestack and xacro.filestack[-1] else top
        found = packages.find(name, current) or packages.find(name, top)
        if found is None:  # the error names the file and line that asks for the package
            packages.resolve(name, "", current, _line_of(current, f"$(find {name})"))
        return str(found)

    saved = substitution_args._eval_find, substitution_args._eval_dict["find"]
    substitution_args._eval_find = substitution_args._eval_dict["find"] = find
    try:
        yield
    finally:
        substitution_args._eval_find, substitution_args._eval_dict["find"] = saved


def _literal_defaults(path: Path) -> dict[str, str]:
    """Plain defaults of the top file's `<xacro:arg>`s, so an argument used before its declaration (as in a
    root element's `name="$(arg robot_name)"`) still gets its default."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError):
        return {}  # xacro reports it
    defaults = {}
    for element in root.iter():
        if not (isinstance(element.tag, str) and element.tag.endswith("}arg") and "xacro" in element.tag):
            continue  # xacro's namespace URI comes in several spellings
        name, default = element.get("name"), element.get("default")
        if name and default is not None and "$" not in default:
            defaults[name] = default
    return defaults


def _zee_error(exc: BaseException) -> ZeeError | None:
    """The ZeeError xacro wrapped (it wraps what a substitution raises), if any."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, ZeeError):
            return seen
        seen = getattr(seen, "exc", None) if isinstance(getattr(seen, "exc", None), BaseException) else seen.__cause__
    return None


def expand(path: Path, args: Mapping[str, str], packages: PackageIndex) -> tuple[str, set[str]]:
    """The expanded XML of `path` and the argument names its files declare."""
    import xacro
    from xacro import substitution_args

    table = _Arguments({**_literal_defaults(path), **args})
    with _LOCK, _find_through(packages, path):
        try:
            # xacro.process_file without its banner, which names the path: the text (and its SHA-256) depend
            # on the files and arguments only, however the path is spelled.
            xacro.init_stacks(str(path))
            doc = xacro.parse(None, str(path))
            xacro.process_doc(doc, mappings=table)
            text = doc.toxml()
        except Exception as exc:  # xacro raises many unrelated types
            if (inner := _zee_error(exc)) is not None:
                raise inner from None
            current = xacro.filestack[-1] if xacro.filestack and xacro.filestack[-1] else path
            if isinstance(missing := getattr(exc, "exc", None), substitution_args.ArgException):
                raise BadXacroArgument(f"{current}: xacro argument '{missing}' has no value and no default; give "
                                       f"--xacro-arg {missing}:=VALUE") from None
            raise XmlSyntaxError(f"xacro failed: {exc}", current) from None
    limits.FILE_BYTES.check(len(text), path, element="xacro output")
    return text, table.declared


def check_declared(args: Mapping[str, str], declared: set[str], files: list[Path]) -> None:
    """BadXacroArgument when a given argument is declared by none of the expanded `files`."""
    unknown = sorted(set(args) - declared)
    if unknown:
        names = ", ".join(sorted(declared)) or "none"
        where = ", ".join(str(f) for f in files) or "no .xacro file"
        raise BadXacroArgument(
            f"--xacro-arg {', '.join(unknown)}: not an argument of {where} (its arguments: {names})"
        )


__all__ = ["BadXacroArgument", "HandDescriptionError", "UnresolvedPackage", "check_declared", "expand",
           "is_xacro", "parse_xacro_args"]
