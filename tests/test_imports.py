"""Dependencies point one way: services -> zee -> schemas (DESIGN's layout, issue 14).

Every module's imports are read with `ast`, statically, function-level and `TYPE_CHECKING` ones included, so a
lazy import cannot hide a dependency the wrong way. Starting a service by its module name at run time
(`python -m services.x.service`, `importlib.import_module`) is no import and is allowed.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"schemas": ("zee", "services"), "zee": ("services",)}  # package -> what it must not import
# Inside zee, the offline pipeline in order: the model, then catalogs, then extraction; physics builds on the model.
PIPELINE = {
    "zee.model": ("zee.catalog", "zee.extraction", "zee.physics", "zee.cli"),
    "zee.catalog": ("zee.extraction", "zee.physics", "zee.cli"),
    "zee.extraction": ("zee.physics", "zee.cli"),
    "zee.physics": ("zee.extraction", "zee.cli"),
}


def imported(path: Path, module: str) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) of every import statement in the file of ``module``; for `from X import y`
    also `X.y`, which may be a module (`from zee import cli`)."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            name = ".".join([*base, *([node.module] if node.module else [])])
            yield node.lineno, name
            yield from ((node.lineno, f"{name}.{alias.name}") for alias in node.names)


def wrong_way(roots: dict[str, tuple[str, ...]], tree: Path = ROOT) -> list[str]:
    """`file:line imports module` for every import of ``tree`` that a package's rule forbids."""
    found: dict[tuple[Path, int], str] = {}  # the first forbidden name of each import statement
    for root, forbidden in roots.items():
        for path in sorted((tree / root.replace(".", "/")).rglob("*.py")):
            parts = path.relative_to(tree).with_suffix("").parts
            module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            for line, name in imported(path, module):
                if any(name == f or name.startswith(f"{f}.") for f in forbidden):
                    found.setdefault((path.relative_to(tree), line), name)
    return [f"{path}:{line} imports {name}" for (path, line), name in found.items()]


def test_schemas_import_neither_zee_nor_services_and_zee_imports_no_service() -> None:
    found = wrong_way(FORBIDDEN)
    assert not found, "imports against services -> zee -> schemas:\n" + "\n".join(found)


def test_the_pipeline_folders_import_only_what_comes_before_them() -> None:
    found = wrong_way(PIPELINE)
    assert not found, "imports against model -> catalog -> extraction (physics: after model):\n" + "\n".join(found)


def test_the_check_sees_lazy_relative_and_type_checking_imports(tmp_path: Path) -> None:
    (tmp_path / "zee" / "sub").mkdir(parents=True)
    (tmp_path / "zee" / "__init__.py").write_text("")
    (tmp_path / "zee" / "sub" / "__init__.py").write_text("from .. import keys\n")
    (tmp_path / "zee" / "model").mkdir()
    (tmp_path / "zee" / "model" / "hand.py").write_text("from zee import cli\n")
    (tmp_path / "zee" / "sub" / "lazy.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import services.a\n"
        "def f():\n    from services.b.service import X\n    import importlib\n"
        "    importlib.import_module('services.c.service')\n")
    assert wrong_way({"zee": ("services",)}, tmp_path) == [
        "zee/sub/lazy.py:3 imports services.a", "zee/sub/lazy.py:5 imports services.b.service"]
    assert wrong_way({"zee.model": ("zee.cli",)}, tmp_path) == ["zee/model/hand.py:1 imports zee.cli"]
    # `from .. import keys` in zee/sub/__init__.py is an import of zee (its `keys`)
    assert wrong_way({"zee.sub": ("zee",)}, tmp_path) == ["zee/sub/__init__.py:1 imports zee"]
