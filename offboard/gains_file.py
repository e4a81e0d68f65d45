"""The file's ``[gains]`` table, in one place: parsed, validated, fingerprinted, written, used.

``offboard tune --write`` stores a design's gain matrix with fingerprints of what it was designed
from: the parsed ``[vehicle]`` table and the parsed ``[controller]`` settings a design depends on
(everything but the design kind and the loop rate, which are stored and compared themselves).
Fingerprints are taken on parsed values, so ``mass = 2`` and ``mass = 2.0`` are the same vehicle,
while any edit that changes a value (``[controller.lqr]`` included) makes the stored gains stale.

:func:`load_or_design` checks the stored table before any design runs: malformed gains are a
:class:`~offboard.config.ConfigError`; stale ones are not used, and the design says why in its
``stale_gains`` (the CLI prints it), never silently.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import tomlkit

from .config import Config, ConfigError, LoopSpec
from .design import Design, design_from_config, design_from_gains, design_model

# [controller] settings that are compared on their own (rate_hz only matters to a discrete design).
NOT_FINGERPRINTED = ("design", "rate_hz")


def _canonical(o: Any) -> Any:
    """Parsed config values as JSON-able plain data (floats stay floats: 2 and 2.0 hash alike)."""
    if isinstance(o, LoopSpec):
        return {"zeta": float(o.zeta), "wn": float(o.wn_rad_s)}
    if dataclasses.is_dataclass(o):
        return {f.name: _canonical(getattr(o, f.name)) for f in dataclasses.fields(o)}
    if isinstance(o, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(o.items())}
    if isinstance(o, (list, tuple, np.ndarray)):
        return [_canonical(v) for v in o]
    if isinstance(o, (bool, str)) or o is None:
        return o
    if isinstance(o, (int, float, np.floating, np.integer)):
        return float(o)
    return str(o)


def _hash(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def vehicle_fingerprint(cfg: Config) -> str:
    """A short hash of the parsed [vehicle] table."""
    return _hash(_canonical(cfg.vehicle))


def controller_fingerprint(cfg: Config) -> str:
    """A short hash of the parsed [controller] settings a design depends on (poles, LQR weights,
    limits), without the design kind and the loop rate (see :data:`NOT_FINGERPRINTED`)."""
    c = _canonical(cfg.controller)
    return _hash({k: v for k, v in c.items() if k not in NOT_FINGERPRINTED})


@dataclass(frozen=True)
class StoredGains:
    """A parsed, well-formed [gains] table."""

    design: str
    rate_hz: float
    vehicle_hash: str
    controller_hash: str | None       # None in files written before it was stored
    state_order: tuple[str, ...]
    input_order: tuple[str, ...]
    K: np.ndarray
    designed_from: Mapping[str, Any]


def parse_gains(cfg: Config) -> StoredGains | None:
    """The file's [gains] table, or None without one. Raises :class:`ConfigError` naming the key."""
    g = cfg.gains
    if not g:
        return None

    def need(key: str, kind, what: str):
        v = g.get(key)
        if not isinstance(v, kind) or isinstance(v, bool):
            raise ConfigError(cfg.path, f"gains.{key}", f"must be {what}; rerun offboard tune --write")
        return v

    def names(key: str) -> tuple[str, ...]:
        v = need(key, list, "a list of names")
        if not all(isinstance(n, str) for n in v):
            raise ConfigError(cfg.path, f"gains.{key}", "must be a list of names; rerun offboard tune --write")
        return tuple(v)

    controller_hash = g.get("controller_hash")
    if controller_hash is not None and not isinstance(controller_hash, str):
        raise ConfigError(cfg.path, "gains.controller_hash", "must be a string; rerun offboard tune --write")
    state_order, input_order = names("state_order"), names("input_order")
    rows = need("K", list, "a matrix (a list of rows)")
    try:
        K = np.array(rows, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(cfg.path, "gains.K", "must be a matrix of numbers; rerun offboard tune --write") from None
    if K.shape != (len(input_order), len(state_order)) or not np.all(np.isfinite(K)):
        raise ConfigError(cfg.path, "gains.K", f"must be a finite {len(input_order)} x {len(state_order)} "
                          "matrix (inputs x states); rerun offboard tune --write")
    designed_from = g.get("designed_from", {})
    if not isinstance(designed_from, Mapping):
        raise ConfigError(cfg.path, "gains.designed_from", "must be a table")
    return StoredGains(design=need("design", str, "a design kind"), rate_hz=float(need("rate_hz", (int, float), "a number")),
                       vehicle_hash=need("vehicle_hash", str, "a string"), controller_hash=controller_hash,
                       state_order=state_order, input_order=input_order, K=K, designed_from=dict(designed_from))


def why_stale(cfg: Config, stored: StoredGains, kind: str) -> str | None:
    """Why the stored gains do not apply to ``cfg`` and design ``kind`` (None when they do)."""
    if stored.design != kind:
        return f"they are for design {stored.design!r}, this flight needs {kind!r}"
    if stored.vehicle_hash != vehicle_fingerprint(cfg):
        return "the [vehicle] table changed since offboard tune --write"
    if stored.controller_hash != controller_fingerprint(cfg):
        return ("the [controller] settings changed since offboard tune --write" if stored.controller_hash
                else "they were written without a [controller] fingerprint")
    if kind == "dlqr" and stored.rate_hz != cfg.controller.rate_hz:
        return f"a discrete design for {stored.rate_hz:g} Hz, the loop runs at {cfg.controller.rate_hz:g} Hz"
    return None


def load_or_design(cfg: Config, kind: str | None = None) -> Design:
    """The design the file's [gains] table stores when it still applies, else a fresh design whose
    ``stale_gains`` says why the stored one was not used. The stored table is checked first (a
    malformed one is a ConfigError before anything is designed); stored gains that apply are used
    as stored on the kind's model, and no gain is computed."""
    kind = kind or cfg.controller.design
    stored = parse_gains(cfg)
    stale = why_stale(cfg, stored, kind) if stored is not None else None
    if stored is None or stale is not None:
        fresh = design_from_config(cfg, kind)
        return dataclasses.replace(fresh, stale_gains=f"stored [gains] not used: {stale}" if stale else "")
    model = design_model(cfg.vehicle, cfg.controller, kind)
    if (stored.state_order, stored.input_order) != (model.design_states, model.inputs):
        raise ConfigError(cfg.path, "gains.state_order", f"stored for states {list(stored.state_order)} and "
                          f"inputs {list(stored.input_order)}, design {kind!r} has {list(model.design_states)} and "
                          f"{list(model.inputs)}; rerun offboard tune --write")
    return design_from_gains(cfg.vehicle, cfg.controller, kind, stored.K, stored.designed_from)


def gains_table(d: Design, cfg: Config) -> dict[str, Any]:
    """What ``offboard tune --write`` stores: ``d``'s gains and the fingerprints of ``cfg``, the
    file as it will read back (without the command line's overrides)."""
    return {
        "design": d.kind,
        "rate_hz": float(d.rate_hz),
        "vehicle_hash": vehicle_fingerprint(cfg),
        "controller_hash": controller_fingerprint(cfg),
        "state_order": list(d.state_order),
        "input_order": list(d.input_order),
        "u_trim": [float(x) for x in d.u_trim],
        "K": [[float(x) for x in row] for row in d.K],
        "designed_from": _canonical(d.spec),
    }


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
    """Replace the file's [gains] table with ``d``'s gains; every other line stays as it was.
    ``config`` is the file as loaded (its fingerprints are stored), not the overridden one."""
    doc = tomlkit.parse(config.path.read_text(encoding="utf-8"))
    table = tomlkit.table()
    table.comment("written by offboard tune --write; delete this table to design anew")
    for key, value in gains_table(d, config).items():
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
