"""Strict JSON for every file and ``--json`` line: NaN and infinities become null."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def json_ready(value: Any) -> Any:
    """``value`` with NaN and ±inf as None (JSON has no such numbers: ``json.dumps`` would
    write a bare NaN that JSON readers reject), numpy scalars as Python ones, tuples as
    lists."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, Mapping):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def to_json(value: Any, indent: int | None = None) -> str:
    """Strict JSON text of ``value``: every JSON file and ``--json`` line goes through here."""
    return json.dumps(json_ready(value), indent=indent, allow_nan=False)


def write_json(path: str | Path, data: Any) -> None:
    """``data`` as indented JSON in ``path``, atomically: readers never see half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(to_json(data, indent=2) + "\n")
        os.replace(tmp, path)
    finally:  # a full disk leaves no half-written temporary file behind
        tmp.unlink(missing_ok=True)
