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


def drain(sock, deadline_s=0.3):
    got = []
    end = time.monotonic() + deadline_s
    sock.settimeout(0.05)
    while time.monotonic() < end:
        try:
            got.append(sock.recvfrom(2048))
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
    relay.to_client.loss = 0.5
    for i in range(400):
        vehicle.sendto(b"%d" % i, ("127.0.0.1", relay.vehicle_port))
        if i % 50 == 0:
            time.sleep(0.002)   # a burst, not a flood: the test is about the relay's choice
    got = drain(client)
    s = relay.stats.to_client
    assert s.received == 400 and 120 < len(got) < 280 and s.dropped == 400 - len(got)
    relay.heal()
    relay.to_client.duplicate = 1.0
    vehicle.sendto(b"x", ("127.0.0.1", relay.vehicle_port))
    assert [d for d, _ in drain(client)] == [b"x", b"x"]
    relay.heal()
    relay.cut(0.3)
    vehicle.sendto(b"lost", ("127.0.0.1", relay.vehicle_port))
    assert drain(client, 0.1) == []
    assert until(lambda: not relay.cutting, 1.0)
    vehicle.sendto(b"back", ("127.0.0.1", relay.vehicle_port))
    assert [d for d, _ in drain(client, 0.2)] == [b"back"]


def test_jitter_reorders(ends):
    relay, vehicle, client = ends
    relay.to_client.jitter_s = 0.05
    for i in range(50):
        vehicle.sendto(b"%03d" % i, ("127.0.0.1", relay.vehicle_port))
    got = [d for d, _ in drain(client)]
    assert sorted(got) == [b"%03d" % i for i in range(50)] and got != sorted(got)
