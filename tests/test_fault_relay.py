"""The fault relay used by the broken-link tests does what it is told."""
import socket
import time

import pytest

from fault_relay import FaultRelay
from waiting import until


@pytest.fixture
def ends():
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(0.5)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(0.5)
    relay = FaultRelay(client.getsockname()[1], seed=1).start()
    yield relay, vehicle, client
    relay.close()
    client.close()
    vehicle.close()


def receive_until(sock, done, timeout_s: float = 10.0) -> list[bytes]:
    """Datagrams read from ``sock`` until ``done(got)`` holds (or ``timeout_s``, for a busy
    machine: the relay is a thread that may wait for a core)."""
    got: list[bytes] = []
    end = time.monotonic() + timeout_s
    sock.settimeout(0.02)
    while not done(got) and time.monotonic() < end:
        try:
            got.append(sock.recvfrom(2048)[0])
        except socket.timeout:
            pass
    return got


def test_relays_both_ways(ends):
    relay, vehicle, client = ends
    vehicle.sendto(b"state", ("127.0.0.1", relay.vehicle_port))
    data, addr = client.recvfrom(2048)
    assert data == b"state"
    client.sendto(b"setpoint", addr)
    assert vehicle.recvfrom(2048)[0] == b"setpoint"


def test_loss_duplication_and_cut(ends):
    relay, vehicle, client = ends
    s = relay.stats.to_client
    relay.to_client.loss = 0.5
    for i in range(400):
        vehicle.sendto(b"%d" % i, ("127.0.0.1", relay.vehicle_port))
        if i % 50 == 0:
            time.sleep(0.002)   # a burst, not a flood: the test is about the relay's choice
    # Until the relay has decided on all 400 and what it passed on has been read.
    got = receive_until(client, lambda g: s.received == 400 and s.sent + s.dropped == 400 and len(g) >= s.sent)
    assert s.received == 400 and 120 < len(got) < 280 and s.dropped == 400 - len(got) and len(got) == s.sent
    relay.heal()
    relay.to_client.duplicate = 1.0
    sent_before = s.sent
    vehicle.sendto(b"x", ("127.0.0.1", relay.vehicle_port))
    assert receive_until(client, lambda g: len(g) >= 2) == [b"x", b"x"]
    assert s.sent - sent_before == 2 and s.duplicated >= 1
    relay.heal()
    relay.cut(60.0)                         # a cut that cannot end while the test looks
    vehicle.sendto(b"lost", ("127.0.0.1", relay.vehicle_port))
    assert until(lambda: s.cut == 1, 10.0)
    assert receive_until(client, bool, 0.1) == []
    relay.cut(0.3)                          # a cut ends by itself
    assert until(lambda: not relay.cutting, 5.0)
    vehicle.sendto(b"back", ("127.0.0.1", relay.vehicle_port))
    assert receive_until(client, bool) == [b"back"]
    assert s.cut == 1


def test_jitter_reorders(ends):
    relay, vehicle, client = ends
    relay.to_client.jitter_s = 0.05
    for i in range(50):
        vehicle.sendto(b"%03d" % i, ("127.0.0.1", relay.vehicle_port))
    got = receive_until(client, lambda g: len(g) >= 50)
    assert sorted(got) == [b"%03d" % i for i in range(50)] and got != sorted(got)
