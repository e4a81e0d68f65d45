"""Storing designed gains back into a vehicle file: atomically, keeping the user's comments."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import tomlkit

from .config import Config
from .design import Design, gains_table


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a reader sees the old file or the new one, never half.

    The temporary file lives in the same directory (os.replace is atomic only within one file
    system) and is fsynced before the rename; the file's mode is kept.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        except FileNotFoundError:
            pass
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _inline(d: dict) -> tomlkit.items.InlineTable:
    t = tomlkit.inline_table()
    for k, v in d.items():
        t[k] = _inline(v) if isinstance(v, dict) else v
    return t


def write_gains(config: Config, d: Design) -> None:
    """Replace the file's [gains] table with ``d``'s gains; every other line stays as it was."""
    doc = tomlkit.parse(config.path.read_text(encoding="utf-8"))
    table = tomlkit.table()
    table.comment("written by offboard tune --write; delete this table to design anew")
    for key, value in gains_table(d, config.raw["vehicle"]).items():
        if key == "K":
            rows = tomlkit.array()
            rows.multiline(True)
            for row in value:
                rows.append(row)
            table[key] = rows
        elif isinstance(value, dict):
            table[key] = _inline(value)
        else:
            table[key] = value
    doc["gains"] = table
    atomic_write_text(config.path, tomlkit.dumps(doc))
