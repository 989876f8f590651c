"""Package lookups (zee.model.packages): one answer per lookup and one read per package.xml within an index."""

from __future__ import annotations

from pathlib import Path

import pytest

from zee.model import packages as packages_module
from zee.model.packages import PackageIndex


def package(directory: Path, name: str) -> Path:
    directory.mkdir(parents=True)
    (directory / "package.xml").write_text(f"<package format='3'><name>{name}</name></package>")
    return directory


def test_each_package_lookup_is_made_once_per_index(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Shadow's 52 `$(find sr_description)` each searched the folders around their file again (parsing every
    package.xml there); an index now answers a repeated lookup from what it found, and a new index (one per
    hand load) looks again."""
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    where = package(tmp_path / "ws" / "lib", "finger_lib")
    near = tmp_path / "ws" / "hand" / "urdf" / "hand.urdf.xacro"
    reads: list[Path] = []
    real = packages_module.package_name

    def counted(directory: Path) -> str | None:
        reads.append(directory)
        return real(directory)

    monkeypatch.setattr(packages_module, "package_name", counted)
    index = PackageIndex.from_env()
    assert index.find("finger_lib", near) == where
    first = len(reads)
    assert first > 0
    assert index.find("finger_lib", near) == where
    assert index.find("missing", near) is None
    after_missing = len(reads)
    assert index.find("missing", near) is None
    assert len(reads) == after_missing  # repeated lookups, found or not, read nothing
    (where / "package.xml").write_text("<package format='3'><name>renamed</name></package>")
    assert index.find("finger_lib", near) == where  # this index keeps its answer ...
    assert PackageIndex.from_env().find("renamed", near) == where  # ... a new one sees the change
