"""The swarm monitor: watches every agent of a loopback swarm through its bridge (true poses and status)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import TYPE_CHECKING, Any

from agent.errors import AgentError

if TYPE_CHECKING:
    from agent.launcher import Proc


class Monitor:
    """Watches every agent through its bridge: true poses (subscription) and status (polled)."""

    def __init__(self, urls: dict[int, str], token: str) -> None:
        self.urls, self.token = urls, token
        self.clients: dict[int, Any] = {}
        self.tracks: dict[int, list[tuple[float, float, float]]] = {i: [] for i in urls}
        self.status: dict[int, dict] = {}

    async def connect(self, timeout: float, procs: list[Proc] | None = None) -> None:
        from bridge.client import BridgeClient
        from bridge.protocol import BridgeError

        deadline = time.monotonic() + timeout
        for i, url in self.urls.items():
            while True:
                c = BridgeClient(url, token=self.token, request_timeout=3.0, backoff_initial=0.2, backoff_max=1.0)
                try:
                    await c.connect()
                    await c.subscribe("true_pose", queue_length=10, callback=lambda m, i=i: self._pose(i, m))
                    break
                except BridgeError as exc:
                    await c.close()
                    for p in procs or []:
                        if p.popen.poll() is not None:
                            raise AgentError(
                                f"agent {p.id} exited with {p.popen.returncode}; see {p.log_path}"
                            ) from exc
                    if time.monotonic() > deadline:
                        raise AgentError(f"robot {i} at {url} did not come up: {exc}") from exc
                    await asyncio.sleep(0.2)
            self.clients[i] = c

    def _pose(self, i: int, msg: Any) -> None:
        if isinstance(msg, dict) and all(isinstance(msg.get(k), float | int) for k in ("t", "x", "y")):
            self.tracks[i].append((float(msg["t"]), float(msg["x"]), float(msg["y"])))

    async def poll(self) -> dict[int, dict]:
        from bridge.protocol import BridgeError

        async def one(i: int) -> None:
            with contextlib.suppress(BridgeError):
                self.status[i] = await self.clients[i].call("status", timeout=2.0)

        await asyncio.gather(*(one(i) for i in self.clients))
        return self.status

    async def call_all(self, service: str) -> None:
        await asyncio.gather(*(c.call(service, timeout=3.0) for c in self.clients.values()))

    async def close(self) -> None:
        await asyncio.gather(*(c.close() for c in self.clients.values()), return_exceptions=True)

    def distance(self, i: int, goal: tuple[float, float]) -> float:
        tr = self.tracks[i]
        if not tr:
            return math.inf
        return math.hypot(tr[-1][1] - goal[0], tr[-1][2] - goal[1])
