"""Shared pieces of the bridge tests: the time unit, a raw wire-speaking peer, a running server."""

from __future__ import annotations

import asyncio
import os
from typing import Any

from websockets.asyncio.client import ClientConnection, connect

from bridge import protocol as p

# Every timing in the bridge tests is a multiple of this (raise it on a slow machine).
UNIT = float(os.environ.get("STEINSWARM_TEST_UNIT", "0.05"))


async def raw_connect(url: str, **kwargs: Any) -> ClientConnection:
    """A websocket that speaks the wire format directly (no BridgeClient in between)."""
    return await connect(url, compression=None, **kwargs)


async def send(ws: ClientConnection, frame: Any) -> None:
    await ws.send(frame if isinstance(frame, bytes | str) else p.encode(frame))


async def recv(ws: ClientConnection, timeout: float = 20 * UNIT) -> dict[str, Any]:
    """The next frame, decoded with the codec of its kind (text frames are JSON, binary ones msgpack)."""
    data = await asyncio.wait_for(ws.recv(), timeout)
    return p.codec_of(data).decode(data)


async def rpc(ws: ClientConnection, frame: Any, timeout: float = 20 * UNIT) -> dict[str, Any]:
    """Send a frame and return the next frame that is not a topic publish."""
    await send(ws, frame)
    while True:
        reply = await recv(ws, timeout)
        if reply.get("op") != "publish":
            return reply


async def assert_alive(ws: ClientConnection) -> None:
    """The connection still answers a valid request."""
    reply = await rpc(ws, {"op": "call_service", "service": "time", "id": "alive"})
    assert reply["op"] == "service_response" and reply["id"] == "alive" and reply["result"] is True
