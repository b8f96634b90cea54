"""Sockets bind loopback, and the service's radio port cannot be shared by another socket."""

import socket

import pytest

from onboard.radio.udp import UdpRadioSource
from sim_bridge.links import LinkSpec, UdpOutLink
from sim_bridge.radio import UdpRadioOutput


def test_a_second_socket_cannot_bind_the_radio_port():
    src = UdpRadioSource("127.0.0.1:0", on_datagram=lambda d, t: None)
    try:
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with pytest.raises(OSError):
            other.bind(src.address)
        other.close()
    finally:
        src.sock.close()


def test_simulator_senders_to_loopback_bind_loopback():
    link = UdpOutLink(LinkSpec.parse("udpout:127.0.0.1:14550", listen=False))
    radio = UdpRadioOutput("127.0.0.1", 14580)
    try:
        assert link._sock.getsockname()[0] == "127.0.0.1"
        assert radio._sock.getsockname()[0] == "127.0.0.1"
    finally:
        link.close()
        radio.close()


def test_the_service_link_to_a_loopback_peer_binds_loopback():
    from onboard.mavlink.link import open_connection

    conn = open_connection("udpout:127.0.0.1:14550", 1, 191)
    try:
        assert conn.port.getsockname()[0] == "127.0.0.1"
    finally:
        conn.close()
