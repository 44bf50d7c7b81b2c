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
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def json_default_finite(o: Any) -> Any:
    """``default=`` for the live streams (status datagrams, intervals.jsonl), which are written with
    ``allow_nan=False``: a non-finite numpy number becomes null; an object of no JSON form becomes
    its ``str`` (an operator display must not stop on one field; replay summaries use
    :func:`json_default`, which raises)."""
    if isinstance(o, np.floating):
        return o.item() if np.isfinite(o) else None
    try:
        return json_default(o)
    except TypeError:
        return str(o)


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` to ``path`` as indented JSON with a final newline (the form of every
    summary.json); returns the path."""
    path = Path(path)
    path.write_text(json.dumps(data, indent=2, default=json_default) + "\n", encoding="utf-8")
    return path
