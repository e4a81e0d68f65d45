"""What every benchmark shares: percentiles, the machine's description, the table, the JSON file."""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

RESULTS_DIR = Path("bench/results")
# A --smoke run checks that a benchmark works; its figures mean nothing and must not replace the
# committed results: without --out it writes here.
SMOKE_DIR = Path(tempfile.gettempdir()) / "quad-offboard-bench-smoke"
PACKAGES = ("numpy", "scipy", "control", "pymavlink", "mavsdk", "numba", "distributed", "quad-offboard")


def summarize(samples: Iterable[float]) -> dict[str, float]:
    """Median, percentiles and spread of ``samples`` (same unit as the samples)."""
    a = np.asarray(list(samples), dtype=float)
    if a.size == 0:
        return {"n": 0}
    p = np.percentile(a, [25, 50, 75, 90, 99, 99.9])
    return {"n": int(a.size), "min": float(a.min()), "p25": float(p[0]), "p50": float(p[1]),
            "p75": float(p[2]), "p90": float(p[3]), "p99": float(p[4]), "p99_9": float(p[5]),
            "max": float(a.max()), "mean": float(a.mean()), "iqr": float(p[2] - p[0])}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": sys.version.split()[0],
            "platform": platform.platform(), "packages": versions,
            "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """Rows as an aligned text table; columns are (key, header, format)."""
    cells = [[h for _, h, _ in columns]]
    for row in rows:
        cells.append([("-" if row.get(k) is None else format(row[k], f)) for k, _, f in columns])
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def proc_stat_cpus() -> dict[str, list[int]]:
    """The ``cpu`` lines of /proc/stat: name ("cpu" for all cores, "cpu0"...) -> jiffies (user,
    nice, system, idle, iowait, irq, softirq, steal, ...); empty where there is no /proc/stat."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return {}
    return {f[0]: [int(x) for x in f[1:]] for f in (line.split() for line in lines) if f and f[0].startswith("cpu")}


def process_cpu_s(pid: int) -> float | None:
    """CPU time (s, user + system, all threads) process ``pid`` used so far, from /proc (Linux;
    None elsewhere or once it is gone). Jiffy resolution (10 ms): over a run of seconds, a share
    of a core to within a fraction of a percent."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_steal() -> tuple[int, int] | None:
    """(steal, total) jiffies of all cores (Linux; None elsewhere). Steal is time the hypervisor
    ran something else while this VM's vCPU wanted to run: the noise a shared VM adds to every
    timing, measured."""
    v = proc_stat_cpus().get("cpu")
    if not v:
        return None
    return (v[7] if len(v) > 7 else 0), sum(v[:8])


def steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """Share of CPU time stolen by the hypervisor between two :func:`cpu_steal` readings (%)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


def parser(description: str, smoke_help: str = "a run of seconds that checks the benchmark works"
           ) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--smoke", action="store_true", help=smoke_help)
    p.add_argument("--out", type=Path, default=None, metavar="FILE.json",
                   help=f"where to write the JSON (default {RESULTS_DIR}/NAME.json; with --smoke "
                        f"{SMOKE_DIR}/NAME.json, so a smoke run never replaces the committed results)")
    return p


def progress(line: str) -> None:
    """A progress line on stderr (the table and the JSON path go to stdout)."""
    print(f"bench: {line}", file=sys.stderr, flush=True)


def result_path(name: str, out: Path | None, smoke: bool) -> Path:
    """Where a benchmark's JSON goes: ``out``, else the committed results (a smoke run: SMOKE_DIR)."""
    return out or (SMOKE_DIR if smoke else RESULTS_DIR) / f"{name}.json"


def write_result(name: str, result: dict[str, Any], out: Path | None, smoke: bool) -> Path:
    """Write the benchmark's JSON (with the machine's description) atomically; return its path."""
    path = result_path(name, out, smoke)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": name, "machine": machine_info(), **result}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path
