"""The dependency rule of DESIGN.md as a table of layers, checked on the source.

Every import (module level and inside functions) is checked: a layer may import only the layers
its row names. ``pipeodo/__init__.py`` imports only the core; no hardware library is imported at module
level (so everything runs and tests on a machine without I2C, CAN or a camera).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: layer -> the layers it may import (itself included). The folders are the layers.
MAY_IMPORT = {
    "pipeodo.core": {"pipeodo.core"},
    "pipeodo.services": {"pipeodo.core", "pipeodo.services"},
    "drivers": {"pipeodo.core", "drivers"},
    "fusion": {"pipeodo.core", "fusion"},
    "mapping": {"pipeodo.core", "mapping"},
    "pipeodo.app": {"pipeodo.core", "pipeodo.services", "pipeodo.app", "drivers", "fusion", "mapping"},
}
HARDWARE = ("smbus2", "can", "serial", "pyrealsense2")


def _layer_of_module(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] == "pipeodo":
        return ".".join(parts[:2]) if len(parts) > 1 else "pipeodo"
    return parts[0] if parts[0] in MAY_IMPORT else None


def _layer_of_path(path: Path) -> str:
    rel = path.relative_to(ROOT).parts
    return f"pipeodo.{rel[1]}" if rel[0] == "pipeodo" else rel[0]


def _imports(path: Path, module_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if module_level_only else list(ast.walk(tree))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "pipeodo":  # from pipeodo import core
                names.update(f"pipeodo.{a.name}" for a in node.names)
    return names


def _sources():
    for pkg in ("pipeodo", "drivers", "fusion", "mapping"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path.parent != ROOT / "pipeodo":  # pipeodo/__init__.py: test_package_init_is_light
                yield path


def test_every_source_file_is_in_a_layer():
    loose = [p.relative_to(ROOT).as_posix() for p in _sources() if _layer_of_path(p) not in MAY_IMPORT]
    assert not loose, f"files outside pipeodo/core, services, app and the three packages: {loose}"


@pytest.mark.parametrize("path", list(_sources()), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_dependency_rule(path):
    layer = _layer_of_path(path)
    allowed = MAY_IMPORT[layer]
    wrong = sorted(m for m in _imports(path, module_level_only=False)
                   if (lay := _layer_of_module(m)) is not None and lay != "pipeodo" and lay not in allowed)
    assert not wrong, f"{path.relative_to(ROOT)} ({layer}) imports {wrong}; {layer} may import {sorted(allowed)}"


@pytest.mark.parametrize("path", list(_sources()), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_hardware_library_at_module_level(path):
    imported = {m.split(".")[0] for m in _imports(path, module_level_only=True)}
    assert not (imported & set(HARDWARE)), (
        f"{path.relative_to(ROOT)} imports {sorted(imported & set(HARDWARE))} at module level"
    )


def test_package_init_is_light():
    layers = {_layer_of_module(m) for m in _imports(ROOT / "pipeodo" / "__init__.py", module_level_only=False)}
    assert layers <= {"pipeodo.core"}, f"pipeodo/__init__.py imports {layers}"


def test_the_table_catches_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from mapping.profile import x\n    import pipeodo.app.cli\n")
    got = {_layer_of_module(m) for m in _imports(bad, module_level_only=False)}
    assert got == {"mapping", "pipeodo.app"}
    assert not got <= MAY_IMPORT["fusion"]
