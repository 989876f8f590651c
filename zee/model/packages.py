"""ROS description packages without ROS: `package://NAME/...` and `$(find NAME)` through `package.xml` names.

A package is a directory holding a `package.xml`; its name is the file's `<name>`, not the folder's. Places
searched, in this order (the first package of a name wins):

1. every `--package-path NAME=DIR`: package NAME is DIR, package.xml or not (a repository checked out under
   another name, with none: agilexrobotics/agx_arm_urdf is `agx_arm_description` to its URDFs);
   every `--package-path DIR`, searched below DIR (at most `SCAN_DEPTH` levels, not inside a package, not in
   hidden folders or folders with a `COLCON_IGNORE`/`CATKIN_IGNORE` file);
2. every directory of `ROS_PACKAGE_PATH`, searched the same way;
3. every prefix of `AMENT_PREFIX_PATH`: `PREFIX/share/NAME`;
4. the description file's neighbourhood: its directory and up to `ANCESTORS` directories above it, each
   itself and its direct sub-folders (a package checked out beside another, as in a workspace's `src/`).
   Here a folder whose name is the package name also counts when it has no `package.xml` (as zee did before).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from zee.errors import HandDescriptionError

SCAN_DEPTH = 4
ANCESTORS = 3
_IGNORE = ("COLCON_IGNORE", "CATKIN_IGNORE", "AMENT_IGNORE")


class UnresolvedPackage(HandDescriptionError):
    """`package://NAME` or `$(find NAME)` names a package found in none of the searched places."""

    code = "unresolved_package"


def package_name(directory: Path) -> str | None:
    """The `<name>` of `directory/package.xml`, or None when there is no readable one."""
    try:
        root = ET.parse(directory / "package.xml").getroot()
    except (OSError, ET.ParseError):
        return None
    name = (root.findtext("name") or "").strip()
    return name or None


def _scan(root: Path, depth: int = SCAN_DEPTH) -> Iterable[tuple[str, Path]]:
    """(name, directory) of every package at or below `root`."""
    if not root.is_dir():
        return
    name = package_name(root)
    if name is not None:
        yield name, root
        return  # packages do not nest
    if depth == 0 or any((root / marker).exists() for marker in _IGNORE):
        return
    try:
        children = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    except OSError:
        return
    for child in children:
        yield from _scan(child, depth - 1)


def _env_paths(variable: str) -> list[Path]:
    return [Path(p) for p in os.environ.get(variable, "").split(os.pathsep) if p]


@dataclass
class PackageIndex:
    """Where packages are looked for, and the packages found there (scanned once, lazily). Each lookup is made
    once and each package.xml read once: a description asks for the same packages from many files (Shadow's
    URDF and SRDF 69 times from 21 files), and the searches around those files look at the same folders. One
    index serves one hand load, so the next load sees packages added or renamed since."""

    package_paths: tuple[Path, ...] = ()
    ros_package_path: tuple[Path, ...] = ()
    ament_prefix_path: tuple[Path, ...] = ()
    named: tuple[tuple[str, Path], ...] = ()  # --package-path NAME=DIR
    _found: dict[str, Path] | None = field(default=None, repr=False)
    _answers: dict[tuple[str, Path | None], Path | None] = field(default_factory=dict, repr=False, compare=False)
    _names: dict[Path, str | None] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_env(cls, package_paths: Iterable[str | Path] = ()) -> PackageIndex:
        entries = [str(p) for p in package_paths]
        named = tuple((name, Path(directory)) for e in entries if "=" in e
                      for name, _, directory in [e.partition("=")])
        return cls(tuple(Path(e) for e in entries if "=" not in e), tuple(_env_paths("ROS_PACKAGE_PATH")),
                   tuple(_env_paths("AMENT_PREFIX_PATH")), named)

    def _packages(self) -> dict[str, Path]:
        if self._found is None:
            self._found = dict(self.named)
            for root in (*self.package_paths, *self.ros_package_path):
                for name, directory in _scan(root):
                    self._found.setdefault(name, directory)
        return self._found

    def find(self, name: str, near: Path | None = None) -> Path | None:
        """The directory of package `name`, looked for as the module docstring says; `near` is the file."""
        key = (name, near)
        if key not in self._answers:
            self._answers[key] = self._look_for(name, near)
        return self._answers[key]

    def _look_for(self, name: str, near: Path | None) -> Path | None:
        if (found := self._packages().get(name)) is not None:
            return found
        for prefix in self.ament_prefix_path:
            if (share := prefix / "share" / name).is_dir():
                return share
        if near is None:
            return None
        by_folder = None
        for directory in neighbourhood(near):
            if directory not in self._names:  # the files of one package search the same folders
                self._names[directory] = package_name(directory)
            if self._names[directory] == name:
                return directory
            by_folder = by_folder or (directory if directory.name == name else None)
        return by_folder

    def folders_named(self, name: str, near: Path) -> list[Path]:
        """The folders around `near` named `name`, with or without a package.xml (a second place to look for a
        package's file when the package found lacks it)."""
        return [directory for directory in neighbourhood(near) if directory.name == name]

    def searched(self, near: Path | None = None) -> str:
        """The places `find` looks in, for an error message."""
        places = [f"--package-path {n}={p}" for n, p in self.named]
        places += [f"--package-path {p}" for p in self.package_paths]
        places += [f"ROS_PACKAGE_PATH {p}" for p in self.ros_package_path]
        places += [f"AMENT_PREFIX_PATH {p}/share" for p in self.ament_prefix_path]
        if near is not None:
            folders = _ancestors(near)
            places.append(f"{folders[0]} and the folders above it up to {folders[-1]}, each with its sub-folders")
        return "; ".join(places)

    def resolve(self, name: str, rest: str, near: Path, line: int | None = None, element: str | None = None) -> Path:
        """`package://name/rest` as a path, or UnresolvedPackage naming `near` (the file that says it)."""
        directory = self.find(name, near)
        if directory is None:
            raise UnresolvedPackage(
                f"package '{name}' not found (searched: {self.searched(near)}); give it with --package-path DIR "
                f"(a folder with its package.xml below) or --package-path {name}=DIR (its folder)", near, line,
                element,
            )
        return directory / rest


def neighbourhood(path: Path) -> Iterable[Path]:
    """The directories the search around a description file looks at, nearest first."""
    for directory in _ancestors(path):
        yield directory
        try:
            yield from sorted(p for p in directory.iterdir() if p.is_dir() and not p.name.startswith("."))
        except OSError:
            continue


def _ancestors(path: Path) -> list[Path]:
    start = path.resolve().parent
    return [start, *list(start.parents)[:ANCESTORS]]
