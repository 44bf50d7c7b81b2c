"""Where scenario and robot files come from: shipped names or paths, and ``base`` scenarios.

Part of :mod:`pipeodo.services.sim.scenario` (which re-exports these names), kept in its own file.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from pipeodo.core import tomlio
from pipeodo.core.config import RobotDescription, load_robot
from pipeodo.core.errors import ConfigError

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
ROBOT_DIR = Path(__file__).resolve().parent / "robots"


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios (files in pipeodo/services/sim/scenarios/)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def scenario_path(name_or_path: str | Path, source: str | None = None) -> Path:
    """A shipped scenario's file, or a TOML path (relative to ``source``'s directory if that is a file)."""
    p = Path(name_or_path)
    if source is not None and not p.is_absolute() and Path(source).is_file() and p.suffix == ".toml":
        p = Path(source).parent / p
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{p}: scenario file not found" + (f" (base of {source})" if source else ""))
        return p
    p = SCENARIO_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        raise ConfigError(
            (f"{source}: base " if source else "")
            + f"unknown scenario {str(name_or_path)!r}: expected a TOML path or one of {', '.join(list_scenarios())}"
        )
    return p


def _replace_lists(base: Any, over: Any) -> Any:
    """Deep-merge ``over`` into ``base``: tables by key, anything else (lists too) replaced."""
    if isinstance(base, dict) and isinstance(over, dict):
        return {**base, **{k: _replace_lists(base[k], v) if k in base else copy.deepcopy(v) for k, v in over.items()}}
    return copy.deepcopy(over)


def merge_base(data: dict, source: str, _depth: int = 0) -> dict:
    """A scenario with ``base = NAME_OR_PATH``: the base scenario's tables with this file's keys over them
    (tables merged key by key, lists such as ``stops`` or ``segments`` replaced; ``[robot]`` then merges
    over the robot defaults as always). Without ``base``: ``data`` unchanged."""
    name = data.get("base")
    if name is None:
        return data
    if _depth > 8:
        raise ConfigError(f"{source}: base scenarios nest more than 8 deep (a cycle?)")
    p = scenario_path(str(name), source)
    base = merge_base(tomlio.loads(p.read_text(encoding="utf-8"), str(p)), str(p), _depth + 1)
    over = {k: v for k, v in data.items() if k != "base"}
    return _replace_lists({k: v for k, v in base.items() if k != "base"}, over)


def list_robots() -> list[str]:
    """Names of the shipped robot descriptions (pipeodo/services/sim/robots/)."""
    return sorted(p.stem for p in ROBOT_DIR.glob("*.toml"))


def load_robot_base(name_or_path: str, source: str = "scenario") -> RobotDescription:
    """A shipped robot description by name (``list_robots()``) or a robot TOML path (relative to the
    scenario file's directory when ``source`` is a path)."""
    p = ROBOT_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        p = Path(name_or_path)
        if not p.is_absolute() and Path(source).parent.is_dir():
            p = Path(source).parent / p
    if not p.is_file():
        raise ConfigError(f"{source}: robot_base {name_or_path!r} is neither a shipped robot "
                          f"({', '.join(list_robots())}) nor a robot TOML file")
    return load_robot(p)
