"""A loopback UDP relay that breaks a MAVLink link on purpose: loss, delay, jitter, duplication,
reordering and full cuts, per direction. Test tooling: it sits between sim-bridge and offboard.

    vehicle  --udpout-->  [vehicle_port]  relay  [client side socket]  --udpout-->  offboard udpin port
    offboard replies go back to the relay's client-side socket and on to the vehicle's source address.

Faults are drawn from a seeded generator, so a test run is repeatable in what the relay decides.
"""
from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, field


@dataclass
class Faults:
    """What happens to each datagram in one direction."""

    loss: float = 0.0            # probability a datagram is dropped
    delay_s: float = 0.0         # fixed added delay
    jitter_s: float = 0.0        # extra delay, uniform in [0, jitter_s]; reorders when > the gap
    duplicate: float = 0.0       # probability a datagram is sent twice
    reorder: float = 0.0         # probability a datagram is held back behind the next ones
    reorder_hold_s: float = 0.01


@dataclass
class DirectionStats:
    received: int = 0
    sent: int = 0
    dropped: int = 0
    cut: int = 0
    duplicated: int = 0


@dataclass
class RelayStats:
    to_client: DirectionStats = field(default_factory=DirectionStats)
    to_vehicle: DirectionStats = field(default_factory=DirectionStats)


class FaultRelay:
    """Relay between a vehicle (which sends to ``vehicle_port``) and a client listening on
    ``client_port``. Start with :meth:`start`, change faults at any time, stop with :meth:`close`."""

    def __init__(self, client_port: int, seed: int = 0, host: str = "127.0.0.1"):
        self.host = host
        self.client_addr = (host, client_port)
        self.vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_sock.bind((host, 0))
        self.client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client_sock.bind((host, 0))
        self.vehicle_port = self.vehicle_sock.getsockname()[1]
        for sock in (self.vehicle_sock, self.client_sock):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.setblocking(False)
        self.to_client = Faults()
        self.to_vehicle = Faults()
        self.stats = RelayStats()
        self._vehicle_addr: tuple[str, int] | None = None
        self._cut_until = 0.0
        self._rng = random.Random(seed)
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int]]] = []
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-relay", daemon=True)

    # --- control -------------------------------------------------------------------------------

    def start(self) -> "FaultRelay":
        self._thread.start()
        return self

    def cut(self, duration_s: float) -> None:
        """Drop everything in both directions for ``duration_s``."""
        self._cut_until = time.monotonic() + duration_s

    @property
    def cutting(self) -> bool:
        return time.monotonic() < self._cut_until

    def heal(self) -> None:
        self._cut_until = 0.0
        self.to_client = Faults()
        self.to_vehicle = Faults()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.vehicle_sock.close()
        self.client_sock.close()

    def __enter__(self) -> "FaultRelay":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the relay -----------------------------------------------------------------------------

    def _schedule(self, now: float, data: bytes, sock: socket.socket, addr, faults: Faults,
                  stats: DirectionStats) -> None:
        stats.received += 1
        if now < self._cut_until:
            stats.cut += 1
            return
        if self._rng.random() < faults.loss:
            stats.dropped += 1
            return
        copies = 2 if self._rng.random() < faults.duplicate else 1
        stats.duplicated += copies - 1
        for _ in range(copies):
            at = now + faults.delay_s + self._rng.uniform(0.0, faults.jitter_s)
            if self._rng.random() < faults.reorder:
                at += faults.reorder_hold_s
            self._seq += 1
            heapq.heappush(self._queue, (at, self._seq, sock, data, addr))

    def _flush(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, sock, data, addr = heapq.heappop(self._queue)
            stats = self.stats.to_client if sock is self.client_sock else self.stats.to_vehicle
            try:
                sock.sendto(data, addr)
                stats.sent += 1
            except OSError:
                stats.dropped += 1

    def _run(self) -> None:
        socks = [self.vehicle_sock, self.client_sock]
        while not self._stop.is_set():
            timeout = 0.05
            if self._queue:
                timeout = max(0.0, min(timeout, self._queue[0][0] - time.monotonic()))
            try:
                ready, _, _ = select.select(socks, [], [], timeout)
            except (OSError, ValueError):
                return
            for s in ready:
                while True:  # drain the socket: a burst must not overflow its buffer
                    try:
                        data, addr = s.recvfrom(65535)
                    except OSError:
                        break
                    now = time.monotonic()      # each datagram its own time: a long drain does not stretch a cut
                    if s is self.vehicle_sock:
                        self._vehicle_addr = addr
                        self._schedule(now, data, self.client_sock, self.client_addr, self.to_client,
                                       self.stats.to_client)
                    elif self._vehicle_addr is not None:
                        self._schedule(now, data, self.vehicle_sock, self._vehicle_addr, self.to_vehicle,
                                       self.stats.to_vehicle)
            self._flush(time.monotonic())
