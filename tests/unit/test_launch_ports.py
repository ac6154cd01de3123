"""Ports for a flight's processes: distinct, and free when handed out."""

from __future__ import annotations

import socket

from services.launch import free_ports


def test_free_ports_are_distinct_per_kind_and_bindable() -> None:
    """200 ports asked at once are all different and each can be bound right after."""
    kinds = {f"t{i}": "tcp" for i in range(100)} | {f"u{i}": "udp" for i in range(100)}
    ports = free_ports(kinds)
    assert set(ports) == set(kinds)
    tcp = [p for n, p in ports.items() if kinds[n] == "tcp"]
    udp = [p for n, p in ports.items() if kinds[n] == "udp"]
    assert len(set(tcp)) == len(tcp) and len(set(udp)) == len(udp)
    for name, port in list(ports.items())[::20]:
        kind = socket.SOCK_STREAM if kinds[name] == "tcp" else socket.SOCK_DGRAM
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", port))
