"""Discovery records (bridge/discovery.py), pure: the TXT record a robot announces and what a browser makes of a
resolved service. The mDNS traffic itself runs only inside private network namespaces
(tests/test_fleet_netns.py)."""

from __future__ import annotations

import pytest

from agent.config import AgentConfig, CommSettings, ConfigError
from bridge.discovery import (
    SERVICE_TYPE,
    DiscoveryError,
    announce_addresses,
    robot_from_service,
    service_name,
    txt_record,
)
from steinswarm import PROTOCOL_VERSION


def test_announced_record_reads_back_as_the_robot():
    name = service_name(4)
    assert name == "steinswarm-4._steinswarm._tcp.local." and name.endswith(SERVICE_TYPE)
    props = {k.encode(): v.encode() for k, v in txt_record(4, auth=True).items()}  # as zeroconf hands them over
    r = robot_from_service(name, ["fe80::1", "10.77.0.4", "127.0.0.1"], 9090, props)
    assert (r.id, r.url, r.version, r.auth, r.name) == (4, "ws://10.77.0.4:9090", PROTOCOL_VERSION, True, name)
    assert r.compatible and r.why_not is None
    v6 = robot_from_service(name, ["fd00::4"], 9091, {b"id": b"4", b"version": b"1", b"auth": b"0"})
    assert v6.url == "ws://[fd00::4]:9091" and not v6.auth


def test_another_protocol_version_is_listed_but_not_compatible():
    r = robot_from_service(
        "x", ["10.0.0.2"], 1, {b"id": b"2", b"version": str(PROTOCOL_VERSION + 1).encode(), b"auth": b"1"}
    )
    assert (
        not r.compatible
        and r.why_not == f"it speaks bridge protocol {PROTOCOL_VERSION + 1}, this one {PROTOCOL_VERSION}"
    )


@pytest.mark.parametrize(
    ("addresses", "port", "props", "message"),
    [
        (["10.0.0.1"], 9090, {b"version": b"1", b"auth": b"1"}, "TXT id must be a non-negative integer, got None"),
        (
            ["10.0.0.1"],
            9090,
            {b"id": b"-3", b"version": b"1", b"auth": b"1"},
            "TXT id must be a non-negative integer, got '-3'",
        ),
        (
            ["10.0.0.1"],
            9090,
            {b"id": b"\xff", b"version": b"1", b"auth": b"1"},
            "TXT id must be a non-negative integer, got None",
        ),
        (["10.0.0.1"], 9090, {b"id": b"1", b"version": b"one", b"auth": b"1"}, "TXT version must be"),
        (["10.0.0.1"], 9090, {b"id": b"1", b"version": b"1", b"auth": b"yes"}, "TXT auth must be 0 or 1, got 'yes'"),
        (["10.0.0.1"], 0, {b"id": b"1", b"version": b"1", b"auth": b"1"}, "no port"),
        (["not-an-ip"], 9090, {b"id": b"1", b"version": b"1", b"auth": b"1"}, "no address"),
    ],
)
def test_malformed_services_are_refused_naming_the_service(addresses, port, props, message):
    with pytest.raises(DiscoveryError, match="service steinswarm-1._steinswarm._tcp.local.: " + message):
        robot_from_service(service_name(1), addresses, port, props)


def test_a_loopback_bridge_is_not_announced():
    with pytest.raises(DiscoveryError, match=r"bridge\.host '127\.0\.0\.1' is loopback"):
        announce_addresses("127.0.0.1")
    assert announce_addresses("10.77.0.9") == ["10.77.0.9"]
    with pytest.raises(ConfigError, match=r"comm\.discover announces this robot, but bridge\.host is '127\.0\.0\.1'"):
        AgentConfig(robot_id=1, comm=CommSettings(discover=True))  # the default host is loopback
    assert AgentConfig(robot_id=1, bridge_host="0.0.0.0", comm=CommSettings(discover=True)).comm.discover
