"""The hand-input options every command and service that loads a hand takes, in one place.

`--package-path DIR` (repeatable), `--xacro-arg NAME:=VALUE` (repeatable), `--end-effector NAME` and
`--palm LINK`. `zee demo` and `zee up` pass them on to the services they start, so every process loads the same
hand.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from zee.model.xacrofile import parse_xacro_args

if TYPE_CHECKING:
    from zee.model.hand import HandModel


@dataclass(frozen=True)
class HandOptions:
    package_paths: tuple[str, ...] = ()
    xacro_args: tuple[str, ...] = ()
    end_effector: str | None = None
    palm: str | None = None

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        group = parser.add_argument_group("hand description")
        group.add_argument("--package-path", action="append", default=[], metavar="DIR",
                           help="look for ROS packages (package.xml) below DIR, for package:// and $(find), or "
                           "NAME=DIR: package NAME is DIR; repeatable; searched before ROS_PACKAGE_PATH, "
                           "AMENT_PREFIX_PATH and the files' folders")
        group.add_argument("--xacro-arg", action="append", default=[], metavar="NAME:=VALUE",
                           help="an argument for the .xacro files (repeatable); others take the files' defaults")
        group.add_argument("--end-effector", metavar="NAME",
                           help="the SRDF end effector to use (default: the one with the most fingers)")
        group.add_argument("--palm", metavar="LINK",
                           help="without an SRDF: the hand's palm link, where its fingers are inferred (for a URDF "
                           "of several hands: a humanoid, a robot with two arms); a link above it will do: the palm "
                           "is then the first link below it where fingers branch, as the summary says")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> HandOptions:
        options = cls(tuple(args.package_path), tuple(args.xacro_arg), args.end_effector, args.palm)
        parse_xacro_args(options.xacro_args)  # a malformed one is an error before anything starts
        return options

    def argv(self) -> list[str]:
        """The same options as command-line arguments, for a service this process starts."""
        out = [f"--package-path={p}" for p in self.package_paths]
        out += [f"--xacro-arg={a}" for a in self.xacro_args]
        out += [f"--end-effector={self.end_effector}"] if self.end_effector else []
        return out + ([f"--palm={self.palm}"] if self.palm else [])

    def load(self, urdf: str | Path, srdf: str | Path | None, open_state: str = "open") -> HandModel:
        from zee.model.hand import HandModel  # Pinocchio is imported only when a hand is loaded
        from zee.model.packages import PackageIndex

        return HandModel(
            urdf, srdf, open_state, packages=PackageIndex.from_env(self.package_paths),
            xacro_args=parse_xacro_args(self.xacro_args), end_effector=self.end_effector, palm=self.palm,
        )
