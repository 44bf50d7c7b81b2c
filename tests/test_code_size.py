"""Small files with one job each: no library file over 500 lines, no function over 100 lines.

A numba kernel may be longer (splitting it costs speed or inlining) when a comment line
``# long kernel: <reason>`` stands directly above its decorator.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 100
SOURCES = sorted(p for pkg in ("pipeodo", "drivers", "fusion", "mapping") for p in (ROOT / pkg).rglob("*.py"))


def _is_numba(fn: ast.FunctionDef) -> bool:
    for d in fn.decorator_list:
        target = d.func if isinstance(d, ast.Call) else d
        name = target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
        if name in ("njit", "jit", "vectorize", "guvectorize"):
            return True
    return False


def _reason(lines: list[str], fn: ast.FunctionDef) -> str | None:
    first = min([d.lineno for d in fn.decorator_list] + [fn.lineno])
    above = lines[first - 2].strip() if first >= 2 else ""
    return above.split(":", 1)[1].strip() if above.startswith("# long kernel:") else None


def long_functions(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    out = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_FUNCTION_LINES and not (_is_numba(node) and _reason(lines, node)):
                out.append(f"{node.name} ({n} lines, line {node.lineno})")
    return out


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_file_and_function_size(path):
    n = len(path.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_FILE_LINES, f"{path.relative_to(ROOT)}: {n} lines (at most {MAX_FILE_LINES}: split it by job)"
    longs = long_functions(path)
    assert not longs, f"{path.relative_to(ROOT)}: functions over {MAX_FUNCTION_LINES} lines: {longs}"


def test_the_size_check_sees_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES + 1))
    p = tmp_path / "m.py"
    p.write_text(f"def f():\n{body}\n\n\n# long kernel: one pass over the rays\n@njit\ndef g():\n{body}\n")
    assert [s.split(" ")[0] for s in long_functions(p)] == ["f"]
