"""A systemd unit that runs ``offboard run`` on a companion computer (``offboard service install``).

Pure text from settings; the command that writes it is :mod:`offboard.cli.service`.

Restart rules follow the exit status (docs/companion.md): a flight that ended as planned or was
stopped by someone (0 complete, 130 interrupted), a configuration error (2), a refused command
(4), an envelope breach (7), NaN (8) or a vehicle taken over by its pilot (9) is not flown again
by itself; no vehicle yet (3: the flight controller still booting) and a broken link (5 stale
state, 6 vehicle lost: the vehicle's own failsafe lands it) are, after ``RestartSec``, a bounded
number of times. ``systemctl stop`` sends SIGTERM, which lands and disarms as Ctrl-C does;
``TimeoutStopSec`` leaves the landing time before systemd kills.
"""
from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

NO_RESTART_EXIT_CODES = (0, 2, 4, 7, 8, 9, 130)
RESTART_SEC_S = 5
START_LIMIT_INTERVAL_S = 600
START_LIMIT_BURST = 5
# Landing from the highest altitude band at the slowest landing speed, plus touchdown and disarm.
STOP_TIMEOUT_S = 120


@dataclass(frozen=True)
class ServiceSettings:
    """What the unit runs: ``executable`` (the ``offboard`` script), the vehicle file, the
    connection, the log root (one folder per flight inside), any further ``offboard run`` flags,
    and the user (with the serial ports' group, dialout)."""

    name: str
    executable: str
    config: Path
    connect: str
    log_root: Path
    run_args: tuple[str, ...] = ()
    user: str | None = None

    def exec_argv(self) -> list[str]:
        return [self.executable, "run", "--config", str(self.config), "--connect", self.connect,
                "--log-root", str(self.log_root), *self.run_args]


def unit_text(s: ServiceSettings) -> str:
    """The systemd unit file for ``s``."""
    user = f"User={s.user}\nSupplementaryGroups=dialout\n" if s.user else ""
    return f"""# written by offboard service install; docs/companion.md explains each line
[Unit]
Description=quad-offboard controller ({s.config.name} on {s.connect})
After=network-online.target
Wants=network-online.target
StartLimitIntervalSec={START_LIMIT_INTERVAL_S}
StartLimitBurst={START_LIMIT_BURST}

[Service]
Type=simple
{user}ExecStart={shlex.join(s.exec_argv())}
WorkingDirectory={s.log_root}
Environment=PYTHONUNBUFFERED=1
# 3 no vehicle yet, 5 stale state, 6 vehicle lost: fly again after {RESTART_SEC_S} s; these never:
Restart=on-failure
RestartSec={RESTART_SEC_S}
RestartPreventExitStatus={' '.join(str(c) for c in NO_RESTART_EXIT_CODES)}
SuccessExitStatus=130
# systemctl stop: SIGTERM lands and disarms (as Ctrl-C); give the landing time before SIGKILL
KillSignal=SIGTERM
KillMode=mixed
TimeoutStopSec={STOP_TIMEOUT_S}

[Install]
WantedBy=multi-user.target
"""
