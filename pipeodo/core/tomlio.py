"""Minimal TOML writer for the robot description and scenarios (tomllib only reads).

Handles what pydantic ``model_dump()`` produces here: nested dicts (tables), lists of
scalars, lists of dicts (arrays of tables), str, int, float, bool. ``None`` values are
omitted (TOML has no null), so optional fields must default to None.
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

from pipeodo.core.errors import ConfigError


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def _emit(d: dict, prefix: str, lines: list[str]) -> None:
    for k, v in d.items():
        if v is None or isinstance(v, dict) or _is_table_list(v):
            continue
        lines.append(f"{k} = {_scalar(v)}")
    for k, v in d.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{name}]")
            _emit(v, name, lines)
        elif _is_table_list(v):
            for item in v:
                lines.append("")
                lines.append(f"[[{name}]]")
                _emit(item, name, lines)


def dumps(d: dict) -> str:
    lines: list[str] = []
    _emit(d, "", lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def loads(text: str, source: str) -> dict:
    """Parse TOML text; a syntax error names ``source`` and the line."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
