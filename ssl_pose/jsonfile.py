"""JSON files written whole or not at all."""
from __future__ import annotations

import json
import os
from typing import Any


def write_json(path: str, value: Any, *, indent: int = 2, sort_keys: bool = False) -> str:
    """Writes ``value`` as JSON (and a final newline) to ``path``, atomically.

    The text goes to a temporary file in the same folder, which then replaces ``path``
    (``os.replace``), so a reader, or a run killed mid-write, never leaves a partial file. NaN
    and infinities are written as JSON's common extension (``NaN``, ``Infinity``), which
    ``json.load`` reads back. The folder must exist. Returns ``path``.
    """
    tmp = f"{path}.{os.getpid()}.tmp"  # same folder, so os.replace stays one rename
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(value, f, indent=indent, sort_keys=sort_keys)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def read_json(path: str) -> Any | None:
    """The JSON value in ``path``, or None when the file is missing or not valid JSON."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
