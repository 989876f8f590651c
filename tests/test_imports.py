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


def imported(path: Path, module: str) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) of every import statement in the file of ``module``."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            name = ".".join([*base, *([node.module] if node.module else [])])
            yield node.lineno, name


def wrong_way(roots: dict[str, tuple[str, ...]], tree: Path = ROOT) -> list[str]:
    """`file:line imports module` for every import of ``tree`` that a package's rule forbids."""
    found = []
    for root, forbidden in roots.items():
        for path in sorted((tree / root).rglob("*.py")):
            parts = path.relative_to(tree).with_suffix("").parts
            module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            for line, name in imported(path, module):
                if name.split(".")[0] in forbidden:
                    found.append(f"{path.relative_to(tree)}:{line} imports {name}")
    return found


def test_schemas_import_neither_zee_nor_services_and_zee_imports_no_service() -> None:
    found = wrong_way(FORBIDDEN)
    assert not found, "imports against services -> zee -> schemas:\n" + "\n".join(found)


def test_the_check_sees_lazy_relative_and_type_checking_imports(tmp_path: Path) -> None:
    (tmp_path / "zee" / "sub").mkdir(parents=True)
    (tmp_path / "zee" / "__init__.py").write_text("")
    (tmp_path / "zee" / "sub" / "__init__.py").write_text("from .. import keys\n")
    (tmp_path / "zee" / "sub" / "lazy.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import services.a\n"
        "def f():\n    from services.b.service import X\n    import importlib\n"
        "    importlib.import_module('services.c.service')\n")
    assert wrong_way({"zee": ("services",)}, tmp_path) == [
        "zee/sub/lazy.py:3 imports services.a", "zee/sub/lazy.py:5 imports services.b.service"]
    # `from .. import keys` in zee/sub/__init__.py is an import of zee (its `keys`)
    assert wrong_way({"zee": ("zee",)}, tmp_path) == ["zee/sub/__init__.py:1 imports zee"]
