"""The vehicle's own OS-chosen UDP ports never take the port a client is about to bind."""

from __future__ import annotations

import socket

from sim_bridge import link as link_mod


class _FakeSock:
    """A UDP socket whose OS-chosen port comes from a script, to replay the collision deterministically."""

    ports: list[int] = []
    closed: list[int] = []

    def __init__(self, *_a):
        self.port = None

    def setsockopt(self, *_a):
        pass

    def setblocking(self, _flag):
        pass

    def bind(self, addr):
        self.port = addr[1] or _FakeSock.ports.pop(0)

    def getsockname(self):
        return ("127.0.0.1", self.port)

    def close(self):
        _FakeSock.closed.append(self.port)


def test_an_os_chosen_port_equal_to_a_client_port_is_rebound(monkeypatch):
    monkeypatch.setattr(link_mod.socket, "socket", _FakeSock)
    _FakeSock.ports, _FakeSock.closed = [14540, 14550, 40001], []
    sock = link_mod._bind_udp(("127.0.0.1", 0), frozenset({14540, 14550}))
    assert sock.getsockname()[1] == 40001
    assert sorted(_FakeSock.closed) == [14540, 14550], "the losing sockets are released once a good one is bound"


def test_a_fixed_bind_port_is_kept_even_if_listed(monkeypatch):
    monkeypatch.setattr(link_mod.socket, "socket", _FakeSock)
    _FakeSock.ports, _FakeSock.closed = [], []
    assert link_mod._bind_udp(("127.0.0.1", 14540), frozenset({14540})).getsockname()[1] == 14540


def test_real_vehicle_links_avoid_the_client_ports(world):
    from sim_bridge.vehicle import SimVehicle, VehicleConfig

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        api = s.getsockname()[1]
    v = SimVehicle(VehicleConfig(world=world, speedup=None, api_port=api, gcs_port=api + 1 if api < 65535 else api - 1))
    v.open()
    try:
        own = {link.local_address[1] for link in v.links}
        assert api not in own and v.config.gcs_port not in own
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", api))  # what MAVSDK's udpin does after the vehicle is up
        client.close()
    finally:
        v.close()
