"""The signatures the docs show are the code's: every documented call of a pipeodo class or function
names only parameters that exist, in an order the signature accepts.

Checked: inline code spans of the form ``pkg.module.Name(args)`` in README.md and docs/*.md, and the
calls in their fenced python blocks whose names the block imports (``from pkg.mod import Name``) or
that a fully qualified span elsewhere in the docs resolves. Arguments are read loosely: ``...`` and
``*`` are skipped, ``name=value`` is a keyword, a bare name a positional, and text in parentheses
after a name (a shape such as ``t_s (N,)``) is a comment.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PACKAGES = ("pipeodo", "fusion", "mapping", "drivers")
SPAN = re.compile(r"`((?:%s)(?:\.\w+)+)\(([^`]*)\)`" % "|".join(PACKAGES))
FENCE = re.compile(r"```python\n(.*?)```", re.S)


def _resolve(dotted: str):
    parts = dotted.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            obj = getattr(obj, name, None)
            if obj is None:
                return None
        return obj
    return None


def _signature(obj) -> inspect.Signature | None:
    try:
        return inspect.signature(obj)
    except (TypeError, ValueError):
        return None


def _split_args(text: str) -> tuple[list[str], list[str]]:
    """(positional names, keyword names) of a loosely written argument list."""
    text = re.sub(r"\([^()]*\)", "", text)  # shapes and nested calls
    text = re.sub(r"\[[^\[\]]*\]", "", text)
    pos, kw = [], []
    for item in (s.strip() for s in text.split(",")):
        if not item or item in ("...", "*", "/") or item.startswith("**"):
            continue
        m = re.match(r"^\*?(\w+)\s*(=|:|$)", item)
        if not m:
            continue
        (kw if m.group(2) == "=" else pos).append(m.group(1))
    return pos, kw


def _check(sig: inspect.Signature, pos_count: int, keywords: list[str]) -> list[str]:
    params = list(sig.parameters.values())
    if params and params[0].name == "self":
        params = params[1:]
    names = {p.name for p in params}
    var_kw = any(p.kind is p.VAR_KEYWORD for p in params)
    var_pos = any(p.kind is p.VAR_POSITIONAL for p in params)
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    problems = [f"no parameter {k!r}" for k in keywords if k not in names and not var_kw]
    if pos_count > len(positional) and not var_pos:
        problems.append(f"{pos_count} positional arguments, the signature takes {len(positional)}")
    return problems


def _spans():
    for doc in DOCS:
        for m in SPAN.finditer(doc.read_text(encoding="utf-8")):
            yield doc, m.group(1), m.group(2)


def _qualified_names() -> dict[str, str]:
    return {dotted.rsplit(".", 1)[1]: dotted for _, dotted, _ in _spans()}


def _block_calls():
    known = _qualified_names()
    for doc in DOCS:
        for block in FENCE.findall(doc.read_text(encoding="utf-8")):
            try:
                tree = ast.parse(block)
            except SyntaxError:
                continue
            names = dict(known)
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
                    names.update({a.asname or a.name: f"{node.module}.{a.name}" for a in node.names})
            for node in ast.walk(tree):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in names:
                    yield doc, names[node.func.id], node


def _cases():
    for doc, dotted, args in _spans():
        yield pytest.param(doc, dotted, *_split_args(args), id=f"{doc.name}:{dotted}")
    for doc, dotted, call in _block_calls():
        pos = ["_"] * sum(not isinstance(a, ast.Starred) for a in call.args)
        kw = [k.arg for k in call.keywords if k.arg]
        yield pytest.param(doc, dotted, pos, kw, id=f"{doc.name}:{dotted}:block{call.lineno}")


CASES = list(_cases())


def test_the_docs_show_signatures():
    assert len(CASES) >= 5, "the docs should show the main constructors"


@pytest.mark.parametrize("doc,dotted,positional,keywords", CASES)
def test_documented_signature_matches_the_code(doc, dotted, positional, keywords):
    obj = _resolve(dotted)
    assert obj is not None, f"{doc.name}: `{dotted}` does not exist"
    sig = _signature(obj)
    if sig is None:
        pytest.skip(f"{dotted}: no introspectable signature")
    problems = _check(sig, len(positional), keywords)
    assert not problems, f"{doc.name}: `{dotted}(...)`: {'; '.join(problems)}; the code has {dotted}{sig}"


def test_the_checker_catches_drift():
    def f(robot, *, sensors=None):
        return robot, sensors

    assert _check(inspect.signature(f), 1, ["sensors"]) == []
    assert _check(inspect.signature(f), 2, []) != []
    assert _check(inspect.signature(f), 1, ["record"]) != []
    assert _split_args("t_s (N,), p_WB (N, 3), quat_wxyz (N, 4)") == (["t_s", "p_WB", "quat_wxyz"], [])
