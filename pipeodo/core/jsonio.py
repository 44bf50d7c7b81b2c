"""JSON output of summaries: numpy scalars and arrays, and paths, as plain JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def json_default(o: Any) -> Any:
    """``default=`` of :func:`json.dumps`: numpy scalars -> Python numbers, arrays -> lists,
    paths -> strings; anything else is a bug and raises ``TypeError``."""
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` to ``path`` as indented JSON with a final newline (the form of every
    summary.json); returns the path."""
    path = Path(path)
    path.write_text(json.dumps(data, indent=2, default=json_default) + "\n", encoding="utf-8")
    return path
