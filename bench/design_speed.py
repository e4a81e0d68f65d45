"""Design speed: `offboard tune` per design kind, wall time from process start, and the design
call alone in-process.

    python -m bench.design_speed [--smoke]
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from offboard.config import DESIGN_KINDS, load_config
from offboard.design import design

from .common import parser, progress, summarize, table, write_result

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "x500.toml"


def process_wall_s(kind: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "offboard", "tune", "--config", str(CONFIG), "--design", kind,
                    "--json"], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def in_process_s(kind: str) -> float:
    cfg = load_config(CONFIG)
    t0 = time.perf_counter()
    design(cfg.vehicle, cfg.controller, kind)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    args = parser(__doc__).parse_args(argv)
    runs = 1 if args.smoke else 7
    rows = []
    for i, kind in enumerate(DESIGN_KINDS):
        progress(f"design_speed {i + 1}/{len(DESIGN_KINDS)}: {kind}")
        in_process_s(kind)  # warm imports and caches once
        # The smoke form starts one `offboard tune` process, not one per kind.
        proc = summarize(process_wall_s(kind) for _ in range(runs if not args.smoke or i == 0 else 0))
        call = summarize(in_process_s(kind) for _ in range(runs * 3))
        rows.append({"design": kind, "process_p50_s": proc.get("p50"), "process_max_s": proc.get("max"),
                     "design_p50_ms": call["p50"] * 1e3, "design_max_ms": call["max"] * 1e3,
                     "process": proc, "design_call": call})
    print(table(rows, [("design", "design", "s"), ("process_p50_s", "offboard tune p50 (s)", ".3f"),
                       ("process_max_s", "max (s)", ".3f"), ("design_p50_ms", "design() p50 (ms)", ".2f"),
                       ("design_max_ms", "max (ms)", ".2f")]))
    path = write_result("design_speed", {"config": str(CONFIG.name), "runs": runs, "rows": rows}, args.out, args.smoke)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
