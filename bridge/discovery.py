"""Finding robots on a LAN: mDNS / DNS-SD with the `zeroconf` package, service type `_steinswarm._tcp`.

An agent with `comm.discover = true` announces its bridge as the service instance `steinswarm-<id>` with the TXT
record `id` (robot id), `version` (bridge protocol version) and `auth` ("1" when commanding needs the token), and
browses for the others; `steinswarm bridge discover` lists what answers. Discovery only says where a robot's
bridge is: it never replaces auth (a discovered robot is read without the token, commanded only with it), and a
robot that speaks another protocol version is listed but not used.

The TXT parsing (`robot_from_service`) is pure; `Announcer`, `Browser` and `discover` are the asyncio I/O around
zeroconf, which sends on every interface of the network namespace it runs in.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import socket
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from bridge.errors import BridgeError
from steinswarm import PROTOCOL_VERSION

log = logging.getLogger("bridge.discovery")

SERVICE_TYPE = "_steinswarm._tcp.local."


class DiscoveryError(BridgeError):
    """A service record that does not describe a robot, or an announcement that cannot be made."""


@dataclass(frozen=True)
class DiscoveredRobot:
    id: int
    url: str  # ws://ADDRESS:PORT of its bridge
    version: int  # bridge protocol version it speaks
    auth: bool  # commanding needs the token
    name: str  # the service instance name

    @property
    def compatible(self) -> bool:
        return self.version == PROTOCOL_VERSION

    @property
    def why_not(self) -> str | None:
        """Why this robot is not used, or None."""
        if self.compatible:
            return None
        return f"it speaks bridge protocol {self.version}, this one {PROTOCOL_VERSION}"


def service_name(robot_id: int) -> str:
    return f"steinswarm-{robot_id}.{SERVICE_TYPE}"


def txt_record(robot_id: int, auth: bool) -> dict[str, str]:
    return {"id": str(robot_id), "version": str(PROTOCOL_VERSION), "auth": "1" if auth else "0"}


def _text(props: Mapping[Any, Any], key: str) -> str | None:
    v = props.get(key.encode(), props.get(key))
    if isinstance(v, bytes):
        try:
            return v.decode()
        except UnicodeDecodeError:
            return None
    return v if isinstance(v, str) else None


def robot_from_service(name: str, addresses: list[str], port: int | None, props: Mapping[Any, Any]) -> DiscoveredRobot:
    """A robot from a resolved service (instance name, addresses, port, TXT properties); `DiscoveryError` names the
    service and what is missing or malformed. IPv4 addresses are preferred."""
    fields = {}
    for key in ("id", "version"):
        text = _text(props, key)
        if text is None or not text.isdigit():
            raise DiscoveryError(f"service {name}: TXT {key} must be a non-negative integer, got {text!r}")
        fields[key] = int(text)
    auth = _text(props, "auth")
    if auth not in ("0", "1"):
        raise DiscoveryError(f"service {name}: TXT auth must be 0 or 1, got {auth!r}")
    if not port:
        raise DiscoveryError(f"service {name}: no port")
    ips = []
    for a in addresses:
        with contextlib.suppress(ValueError):
            ips.append(ipaddress.ip_address(a))
    if not ips:
        raise DiscoveryError(f"service {name}: no address")
    ip = sorted(ips, key=lambda x: (x.version, x.is_loopback, x.is_link_local))[0]
    host = str(ip) if ip.version == 4 else f"[{ip}]"
    return DiscoveredRobot(fields["id"], f"ws://{host}:{port}", fields["version"], auth == "1", name)


def local_addresses() -> list[str]:
    """This network namespace's IPv4 addresses other than loopback (what an agent bound to 0.0.0.0 announces)."""
    import ifaddr

    out = []
    for adapter in ifaddr.get_adapters():
        for ip in adapter.ips:
            if isinstance(ip.ip, str) and not ipaddress.ip_address(ip.ip).is_loopback:
                out.append(ip.ip)
    return sorted(set(out))


def announce_addresses(host: str) -> list[str]:
    """The addresses to announce for a bridge bound to `host`: every non-loopback IPv4 address for 0.0.0.0 / "",
    else `host` itself (resolved); a loopback or unresolvable host is refused (other robots could not reach it)."""
    if host in ("0.0.0.0", "", "::"):
        addrs = local_addresses()
        if not addrs:
            raise DiscoveryError("no network address to announce (only loopback is up)")
        return addrs
    try:
        addr = socket.getaddrinfo(host, None, socket.AF_INET)[0][4][0]
    except OSError as exc:
        raise DiscoveryError(f"cannot resolve bridge.host {host!r} to announce it: {exc}") from exc
    if ipaddress.ip_address(addr).is_loopback:
        raise DiscoveryError(
            f"bridge.host {host!r} is loopback: other robots cannot reach it; bind 0.0.0.0 or this robot's address"
        )
    return [addr]


def start_zeroconf() -> Any:
    """An `AsyncZeroconf` on every interface of this network namespace; DiscoveryError when it cannot start (no
    interface with an IPv4 address, sockets refused)."""
    from zeroconf.asyncio import AsyncZeroconf

    try:
        return AsyncZeroconf()
    except (RuntimeError, OSError) as exc:
        raise DiscoveryError(f"cannot start mDNS: {exc}") from exc


class Announcer:
    """Announces one robot's bridge until `close()`."""

    def __init__(self, robot_id: int, port: int, addresses: list[str], auth: bool) -> None:
        self.robot_id, self.port, self.addresses, self.auth = robot_id, port, addresses, auth
        self._zc: Any = None
        self._info: Any = None

    async def start(self, zc: Any | None = None) -> None:
        from zeroconf import NonUniqueNameException, ServiceInfo

        self._own = zc is None
        self._zc = zc or start_zeroconf()
        self._info = ServiceInfo(
            SERVICE_TYPE,
            service_name(self.robot_id),
            port=self.port,
            properties=txt_record(self.robot_id, self.auth),
            parsed_addresses=self.addresses,
        )
        try:  # zeroconf hands back a task that ends once the name is probed and announced
            await (await self._zc.async_register_service(self._info))
        except NonUniqueNameException:
            raise DiscoveryError(f"another robot on this network already announces robot id {self.robot_id}") from None

    async def close(self) -> None:
        if self._zc is None:
            return
        with contextlib.suppress(Exception):  # the goodbye packets: the others drop this robot at once
            await (await self._zc.async_unregister_service(self._info))
        if self._own:
            await self._zc.async_close()
        self._zc = None


class Browser:
    """Keeps `robots` (service name -> DiscoveredRobot) current; `on_change(robot, present)` is called from the
    event loop when one appears, changes or goes. Services that do not describe a robot are logged and skipped."""

    def __init__(self, on_change: Callable[[DiscoveredRobot, bool], Any] | None = None) -> None:
        self.on_change = on_change
        self.robots: dict[str, DiscoveredRobot] = {}
        self.errors: dict[str, str] = {}
        self._zc: Any = None
        self._browser: Any = None
        self._tasks: set[asyncio.Task] = set()

    async def start(self, zc: Any | None = None) -> None:
        from zeroconf.asyncio import AsyncServiceBrowser

        self._own = zc is None
        self._zc = zc or start_zeroconf()
        self._browser = AsyncServiceBrowser(self._zc.zeroconf, SERVICE_TYPE, handlers=[self._changed])

    def _changed(self, zeroconf: Any, service_type: str, name: str, state_change: Any) -> None:
        from zeroconf import ServiceStateChange

        if state_change is ServiceStateChange.Removed:
            robot = self.robots.pop(name, None)
            if robot is not None and self.on_change is not None:
                self.on_change(robot, False)
            return
        task = asyncio.ensure_future(self._resolve(name))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _resolve(self, name: str) -> None:
        from zeroconf.asyncio import AsyncServiceInfo

        info = AsyncServiceInfo(SERVICE_TYPE, name)
        if not await info.async_request(self._zc.zeroconf, 3000):
            log.debug("service %s did not resolve", name)
            return
        try:
            robot = robot_from_service(name, info.parsed_addresses(), info.port, info.properties or {})
        except DiscoveryError as exc:
            if self.errors.get(name) != str(exc):
                log.warning("%s", exc)
            self.errors[name] = str(exc)
            return
        if self.robots.get(name) == robot:
            return
        self.robots[name] = robot
        if self.on_change is not None:
            self.on_change(robot, True)

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._browser is not None:
            await self._browser.async_cancel()
        if self._zc is not None and self._own:
            await self._zc.async_close()
        self._zc = self._browser = None


async def discover(seconds: float = 3.0) -> tuple[list[DiscoveredRobot], dict[str, str]]:
    """Browse for `seconds`: the robots that answered (by id, then URL) and the services that were not robots
    (name -> why)."""
    browser = Browser()
    await browser.start()
    try:
        await asyncio.sleep(seconds)
    finally:
        await browser.close()
    return sorted(browser.robots.values(), key=lambda r: (r.id, r.url)), dict(browser.errors)


__all__ = [
    "SERVICE_TYPE",
    "Announcer",
    "Browser",
    "DiscoveredRobot",
    "DiscoveryError",
    "announce_addresses",
    "discover",
    "robot_from_service",
    "service_name",
    "start_zeroconf",
    "txt_record",
]
