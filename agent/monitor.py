"""The swarm monitor: watches every agent of a loopback swarm through its bridge (true poses and status)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import TYPE_CHECKING, Any

from agent.errors import AgentError
from sim_hw.truth import truth_samples

if TYPE_CHECKING:
    from agent.launcher import Proc


class Monitor:
    """Watches every agent through its bridge: true poses (subscription) and status (polled)."""

    def __init__(self, urls: dict[int, str], token: str, truth_urls: dict[int, str] | None = None) -> None:
        """`urls`: the agents' bridges (status, commands); `truth_urls`: where the true poses come from when not
        from the agents (each robot's own simulator process, which outlives a killed agent)."""
        self.urls, self.token, self.truth_urls = urls, token, truth_urls
        self.clients: dict[int, Any] = {}
        self.truth_clients: dict[int, Any] = {}
        self.tracks: dict[int, list[tuple[float, float, float]]] = {i: [] for i in urls}
        self.status: dict[int, dict] = {}

    async def connect(self, timeout: float, procs: list[Proc] | None = None) -> None:
        deadline = time.monotonic() + timeout
        for i, url in self.urls.items():
            truth = None if self.truth_urls is None else self.truth_urls[i]
            self.clients[i] = await self._client(i, url, truth is None, deadline, procs)
            if truth is not None:
                self.truth_clients[i] = await self._client(i, truth, True, deadline, procs)

    async def _client(self, i: int, url: str, poses: bool, deadline: float, procs: list[Proc] | None) -> Any:
        """A connected client of robot i's bridge at `url` (subscribed to `true_pose` if `poses`), retried until
        `deadline`; AgentError when an agent exits meanwhile or the bridge does not come up."""
        from bridge.client import BridgeClient
        from bridge.protocol import BridgeError

        while True:
            c = BridgeClient(url, token=self.token, request_timeout=3.0, backoff_initial=0.2, backoff_max=0.5)
            try:
                await c.connect()
                if poses:
                    await c.subscribe("true_pose", queue_length=10, callback=lambda m, i=i: self._pose(i, m))
                return c
            except BridgeError as exc:
                await c.close()
                for p in procs or []:
                    if p.popen.poll() is not None:
                        raise AgentError(f"agent {p.id} exited with {p.popen.returncode}; see {p.log_path}") from exc
                if time.monotonic() > deadline:
                    raise AgentError(f"robot {i} at {url} did not come up: {exc}") from exc
                await asyncio.sleep(0.2)

    def _pose(self, i: int, msg: Any) -> None:
        samples = truth_samples(msg)
        if samples is not None:
            self.tracks[i].extend(samples)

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
        clients = [*self.clients.values(), *self.truth_clients.values()]
        await asyncio.gather(*(c.close() for c in clients), return_exceptions=True)

    def distance(self, i: int, goal: tuple[float, float]) -> float:
        tr = self.tracks[i]
        if not tr:
            return math.inf
        return math.hypot(tr[-1][1] - goal[0], tr[-1][2] - goal[1])
