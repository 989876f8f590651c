"""Package lookups (zee.model.packages): one answer per lookup and one read per package.xml within an index."""

from __future__ import annotations

from pathlib import Path

import pytest
from handtext import SRDF, URDF, box_stl, write_hand

from zee.errors import MissingMesh
from zee.model import packages as packages_module
from zee.model.hand import HandModel
from zee.model.packages import PackageIndex, UnresolvedPackage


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


def test_a_mesh_missing_from_the_package_is_looked_for_in_the_folder_of_its_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """robotology/icub-models: `package://iCub/meshes/...` names meshes kept in a folder `iCub` with no package.xml,
    beside `iCub_manual`, whose package.xml is named iCub and wins the lookup. zee said only "not found"."""
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    manual = package(tmp_path / "models" / "tiny_manual", "tiny")
    (tmp_path / "models" / "tiny" / "meshes").mkdir(parents=True)
    (tmp_path / "models" / "tiny" / "meshes" / "tip.stl").write_text(box_stl((0.005, 0.01, 0.04)))
    robots = tmp_path / "models" / "tiny" / "robots"
    robots.mkdir()
    urdf = URDF.replace('<box size="0.005 0.01 0.04"/>', '<mesh filename="package://tiny/meshes/tip.stl"/>', 1)
    hand = HandModel(*write_hand(robots, urdf, SRDF))
    assert [g.meshPath for g in hand.geom.geometryObjects if g.meshPath.endswith(".stl")] == [
        str(tmp_path / "models" / "tiny" / "meshes" / "tip.stl")]
    with pytest.raises(MissingMesh) as missing:
        HandModel(*write_hand(robots, urdf.replace("tip.stl", "gone.stl"), SRDF))
    assert missing.value.problem == (f"mesh file 'package://tiny/meshes/gone.stl' not found (package 'tiny' is "
                                     f"{manual}; give the right one with --package-path DIR)")


def test_a_package_without_package_xml_is_named_on_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """agilexrobotics/agx_arm_urdf has no package.xml, and its URDFs call it `agx_arm_description`: the message
    said to give its folder with --package-path DIR, which could not work. `--package-path NAME=DIR` names it."""
    for variable in ("ROS_PACKAGE_PATH", "AMENT_PREFIX_PATH"):
        monkeypatch.delenv(variable, raising=False)
    checkout = tmp_path / "checkouts" / "arm_urdf"
    (checkout / "meshes").mkdir(parents=True)
    (checkout / "meshes" / "tip.stl").write_text(box_stl((0.005, 0.01, 0.04)))
    robots = tmp_path / "elsewhere"
    robots.mkdir()
    mesh = '<mesh filename="package://arm_description/meshes/tip.stl"/>'
    urdf = URDF.replace('<box size="0.005 0.01 0.04"/>', mesh, 1)
    paths = write_hand(robots, urdf, SRDF)
    with pytest.raises(UnresolvedPackage) as missing:
        HandModel(*paths)
    assert "give it with --package-path DIR (a folder with its package.xml below) or --package-path " \
        "arm_description=DIR (its folder)" in missing.value.problem
    hand = HandModel(*paths, packages=PackageIndex.from_env([f"arm_description={checkout}"]))
    assert [g.meshPath for g in hand.geom.geometryObjects if g.meshPath.endswith(".stl")] == [
        str(checkout / "meshes" / "tip.stl")]
