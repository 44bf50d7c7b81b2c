"""The dependency rule of DESIGN.md, checked on the source (module-level imports).

drivers, fusion and mapping import pipeodo core and never each other; only the wiring
modules (pipeodo.pipeline, pipeodo.live, pipeodo.cli, pipeodo.commands) combine them;
pipeodo/__init__.py imports none of them; no hardware library is imported at module level.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeodo", "drivers", "fusion", "mapping")
WIRING = ("pipeodo/pipeline.py", "pipeodo/frontends.py", "pipeodo/live", "pipeodo/cli.py", "pipeodo/commands/")
HARDWARE = ("smbus2", "can", "serial", "pyrealsense2")


def _imports(path: Path, module_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if module_level_only else list(ast.walk(tree))
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _sources():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield pkg, path


@pytest.mark.parametrize("pkg,path", list(_sources()), ids=lambda x: str(x) if isinstance(x, str) else x.name)
def test_dependency_rule(pkg, path):
    rel = path.relative_to(ROOT).as_posix()
    if rel.startswith(WIRING):
        return
    imported = _imports(path, module_level_only=False)
    others = {p for p in PACKAGES if p not in (pkg, "pipeodo")}
    assert not (imported & others), f"{rel} imports {sorted(imported & others)}"
    if pkg == "pipeodo":
        assert not (imported & {"drivers", "fusion", "mapping"}), f"core module {rel} imports a sibling package"


@pytest.mark.parametrize("pkg,path", list(_sources()), ids=lambda x: str(x) if isinstance(x, str) else x.name)
def test_no_hardware_library_at_module_level(pkg, path):
    imported = _imports(path, module_level_only=True)
    assert not (imported & set(HARDWARE)), f"{path.relative_to(ROOT)} imports {sorted(imported & set(HARDWARE))} at module level"


def test_package_init_is_light():
    assert _imports(ROOT / "pipeodo" / "__init__.py", module_level_only=False) <= {"pipeodo"}
