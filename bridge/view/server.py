"""The view server: one bridge server for the browser pages, one bridge client per robot, the page over HTTP.

    view = ViewServer([(0, "ws://127.0.0.1:9090"), (1, "ws://127.0.0.1:9091")], bounds=(-1.5, 1.5, -1.5, 1.5))
    await view.start()          # prints nothing; view.url is the page's address
    ...
    await view.stop()

Pages speak the bridge protocol's JSON form to it (it is a `BridgeServer`): they subscribe to `fleet/state`,
`fleet/particles` and `fleet/status` (composed by `bridge.view.core.ViewCore` at bounded rates) and call the
services `scene`, `goal` `{robot, x, y}`, `stop` / `resume` `{robot: id | "all"}`. The commands are forwarded
to the robots with the robots' token; a page needs the view's own token (`auth`) for them when it has one.

Towards each robot it holds one `BridgeClient` (msgpack, reconnecting) with at most three subscriptions, each
throttled by the robot's server: `pose` (15 Hz), `plan` (10 Hz) and, only while some page shows particles,
`belief` (4 Hz); plus one `status` call a second. However many pages are open, a robot serves one subscriber.

The page itself (`bridge/view/static/`) is served over HTTP on the same port: websockets' `process_request`
answers plain GETs, and a websocket upgrade on any path reaches the bridge.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import mimetypes
from collections.abc import Callable
from http import HTTPStatus
from importlib import resources
from typing import Any

from websockets.datastructures import Headers
from websockets.http11 import Response

from bridge.client import BridgeClient, RequestRefused, normalize_url
from bridge.errors import BridgeError, ProtocolError, ServiceError
from bridge.server import BridgeServer
from bridge.view.core import ViewCore, ViewError

log = logging.getLogger("bridge.view")

STATIC_FILES = ("view.html", "view.js", "view.css")
POSE_THROTTLE_MS = 66  # about the rate of fleet/state (15 Hz): faster poses would only be dropped here
PLAN_THROTTLE_MS = 100
BELIEF_THROTTLE_MS = 250
STATUS_PERIOD_S = 1.0
PARTICLES_IDLE_S = 5.0  # unsubscribe the robots' beliefs this long after the last page stopped showing particles


def static_file(name: str) -> bytes:
    """One of the page's files, from the installed package."""
    return resources.files("bridge.view").joinpath("static", name).read_bytes()


class _Robot:
    """The asyncio side of one robot: its client and its subscriptions."""

    def __init__(self, key: str, url: str) -> None:
        self.key, self.url = key, url
        self.client: BridgeClient | None = None
        self.belief_sub: Any = None


class ViewServer:
    """Serves the page and the fleet topics; see the module docstring.

    robots: `(id, url)` per robot (`id` None: read from the robot's `info`).
    robot_token: the token the robots need for commands (and reads, without public_read).
    token: the view's own token: pages must `auth` with it before commanding; None: commands need no auth
        (only sensible on 127.0.0.1).
    bounds: the arena `(xmin, xmax, ymin, ymax)`; goals outside it are refused. obstacles: the scene's.
    replay: a `bridge.view.replay.Replay` to play instead of live robots (robots is then ignored).
    """

    def __init__(
        self,
        robots: list[tuple[int | str | None, str]],
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        robot_token: str | None = None,
        token: str | None = None,
        bounds: tuple[float, float, float, float] | None = None,
        obstacles: list[dict[str, Any]] | None = None,
        replay: Any = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.replay = replay
        if replay is not None:
            robots, bounds, obstacles = replay.robots(), replay.bounds, replay.obstacles
        else:
            robots = [(rid, normalize_url(url)) for rid, url in robots]  # host, host:port -> ws://host:port
        self.core = ViewCore(robots, bounds, obstacles)
        self.robot_token = robot_token
        self._links = {key: _Robot(key, r.url) for key, r in self.core.robots.items()}
        self.server = BridgeServer(
            host, port, token=token, public_read=True, info={"role": "steinswarm view"}, process_request=self._http
        )
        self._clock = clock
        self._tasks: list[asyncio.Task] = []
        self._wake = asyncio.Event()
        self._particles_wanted_at = -1e18
        self._pump_at = 0.0  # when the pump wakes next (its clock)
        self.http_requests = 0
        self._register()

    # -- the page's API ------------------------------------------------------------------------------

    def _register(self) -> None:
        s = self.server
        for topic, kind, text in (
            ("fleet/state", "steinswarm/FleetState", "every robot's pose, goal, mode and plan (15 Hz)"),
            ("fleet/particles", "steinswarm/FleetParticles", "every robot's belief particles in mm (4 Hz)"),
            ("fleet/status", "steinswarm/FleetStatus", "every robot's status and link (1 Hz)"),
        ):
            s.add_topic(topic, kind, description=text)
        s.add_service("scene", self._svc_scene, description="arena bounds, obstacles, robots, replay length")
        s.add_service("goal", self._svc_goal, commanding=True, description="send robot {robot} to {x, y}")
        s.add_service("stop", lambda a: self._command("stop", a), commanding=True, description="stop {robot|all}")
        s.add_service("resume", lambda a: self._command("resume", a), commanding=True, description="resume")
        if self.replay is not None:
            s.add_service("replay", self._svc_replay, description="{action: play|pause|seek, t?}")

    def _svc_scene(self, args: dict[str, Any]) -> dict[str, Any]:
        self.core.resend()  # a page (re)loading wants every frame at once
        self._wake.set()
        out = self.core.scene_msg()
        out["auth_required"] = self.server.token is not None
        out["replay"] = None if self.replay is None else self.replay.state(self._now())
        return out

    async def _svc_goal(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.replay is not None:
            raise ServiceError("this is a replay: goals cannot be sent")
        _only(args, ("robot", "x", "y"), "goal")
        r = self.core.check_goal(args.get("robot"), args.get("x"), args.get("y"))
        values = await self._call(r.key, "goal", {"x": float(args["x"]), "y": float(args["y"])})
        if isinstance(values, dict) and isinstance(values.get("goal"), list):
            r.status["goal"] = values["goal"]  # shown at once, not at the next status poll
            self.core.resend()
            self._wake.set()
        return {"robot": r.id, **(values if isinstance(values, dict) else {})}

    async def _command(self, service: str, args: dict[str, Any]) -> dict[str, Any]:
        if self.replay is not None:
            raise ServiceError(f"this is a replay: {service} cannot be sent")
        _only(args, ("robot",), service)
        if "robot" not in args:
            raise ProtocolError(f"args of {service}: missing field 'robot' (a robot id or \"all\")")
        targets = self.core.targets(args["robot"])
        results = await asyncio.gather(*(self._call(r.key, service, {}) for r in targets), return_exceptions=True)
        out, failed = {}, []
        for r, res in zip(targets, results, strict=True):
            if isinstance(res, BaseException):
                failed.append(str(res))
            else:
                out[str(r.id)] = res.get("mode") if isinstance(res, dict) else res
                if isinstance(res, dict) and isinstance(res.get("mode"), str):
                    r.status["mode"] = res["mode"]
        self.core.resend()
        self._wake.set()
        if failed:
            raise ServiceError("; ".join(failed))
        return {"modes": out}

    async def _call(self, key: str, service: str, args: dict[str, Any]) -> Any:
        """Forward a command to one robot; ServiceError with the robot's id and its answer when it fails."""
        r = self.core.robots[key]
        client = self._links[key].client
        if client is None or not client.connected:
            text = f"robot {r.id}: not connected ({r.link_error or 'connecting'})"
            self.core.note_error(key, text)
            raise ServiceError(text)
        try:
            return await client.call(service, args, timeout=3.0)
        except BridgeError as exc:
            text = f"robot {r.id} refused {service}: {exc}"
            self.core.note_error(key, text)
            raise ServiceError(text) from None

    def _svc_replay(self, args: dict[str, Any]) -> dict[str, Any]:
        _only(args, ("action", "t", "speed"), "replay")
        action = args.get("action")
        if action == "play":
            self.replay.play(self._now())
        elif action == "pause":
            self.replay.pause(self._now())
        elif action == "seek":
            t = args.get("t")
            if not isinstance(t, int | float) or isinstance(t, bool) or t != t:
                raise ProtocolError(f"args of replay: seek needs a number t (s), got {t!r}")
            self.replay.seek(float(t), self._now())
        else:
            raise ProtocolError(f"args of replay: action must be play, pause or seek, got {action!r}")
        self.core.resend()
        self._wake.set()
        return self.replay.state(self._now())

    # -- HTTP: the page ---------------------------------------------------------------------------------

    def _http(self, connection: Any, request: Any) -> Response | None:
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None
        self.http_requests += 1
        path = request.path.split("?", 1)[0]
        name = "view.html" if path in ("/", "/index.html") else path.lstrip("/")
        if name == "favicon.ico":
            return Response(204, "No Content", Headers([("Content-Length", "0")]))
        if name not in STATIC_FILES:
            return connection.respond(HTTPStatus.NOT_FOUND, f"not found: {path}; the page is at /\n")
        body = static_file(name)
        kind = mimetypes.guess_type(name)[0] or "application/octet-stream"
        headers = Headers(
            [
                ("Content-Type", f"{kind}; charset=utf-8"),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-cache"),
                ("X-Content-Type-Options", "nosniff"),
            ]
        )
        return Response(200, "OK", headers, body)

    # -- lifecycle -------------------------------------------------------------------------------------

    def _now(self) -> float:
        return self._clock() if self._clock is not None else asyncio.get_running_loop().time()

    async def start(self) -> None:
        await self.server.start()
        self._tasks.append(asyncio.create_task(self._pump(), name="view-pump"))
        if self.replay is not None:
            self.replay.play(self._now())
            return
        for link in self._links.values():
            self._tasks.append(asyncio.create_task(self._robot_task(link), name=f"view-{link.key}"))

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        # all at once: each close may wait out its close handshake (websockets' close_timeout, 10 s)
        clients = [link.client for link in self._links.values() if link.client is not None]
        await asyncio.gather(*(c.close() for c in clients), return_exceptions=True)
        await self.server.stop()

    async def __aenter__(self) -> ViewServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def url(self) -> str:
        """The page's address."""
        return "http" + self.server.url[2:] + "/"

    # -- the loops ------------------------------------------------------------------------------------

    async def _pump(self) -> None:
        """Publish the frames the core says are due; sleep until the next one can be (or news arrives)."""
        while True:
            now = self._now()
            if self.replay is not None:
                self.replay.feed(self.core, now)
            for topic, msg in self.core.due(now):
                self.server.publish(topic, msg)
            due = self.core.next_due()
            wait = 0.5 if due is None else max(0.005, due - now)
            if self.replay is not None and self.replay.playing:
                wait = min(wait, self.core.periods["fleet/state"])
            self._wake.clear()
            self._pump_at = now + wait
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), wait)

    def _news(self) -> None:
        self._wake.set()

    async def _robot_task(self, link: _Robot) -> None:
        """Connect (retrying while the robot is unreachable), subscribe, then poll status and manage particles."""
        key, core = link.key, self.core
        delay = 0.2
        while True:
            client = BridgeClient(
                link.url, token=self.robot_token, request_timeout=3.0, backoff_initial=0.2, backoff_max=2.0
            )
            try:
                await client.connect()
                core.on_info(key, await client.call("info"))
                # An agent without these topics (an older version): poses from its status, no plan drawn.
                with contextlib.suppress(RequestRefused):
                    await client.subscribe("pose", POSE_THROTTLE_MS, callback=lambda m: self._in(core.on_pose, key, m))
                with contextlib.suppress(RequestRefused):
                    await client.subscribe("plan", PLAN_THROTTLE_MS, callback=lambda m: self._in(core.on_plan, key, m))
                break
            except BridgeError as exc:
                core.on_link(key, False, 0, str(exc))
                await client.close()
                self._news()
                await asyncio.sleep(delay)
                delay = min(2.0, delay * 2)
        link.client = client
        log.info("robot %s connected at %s", core.robots[key].id, link.url)
        while True:
            core.on_link(key, client.connected, client.reconnects, None if client.connected else "reconnecting")
            if client.connected:
                with contextlib.suppress(BridgeError):
                    core.on_status(key, await client.call("status", timeout=2.0), self._now())
                await self._manage_particles(link)
            self._news()
            await asyncio.sleep(STATUS_PERIOD_S)

    async def _manage_particles(self, link: _Robot) -> None:
        """Subscribe the robot's beliefs while some page shows particles; unsubscribe a while after none does."""
        now = self._now()
        if self.server.subscribers("fleet/particles") > 0:
            self._particles_wanted_at = now
        wanted = now - self._particles_wanted_at < PARTICLES_IDLE_S
        client = link.client
        if wanted and link.belief_sub is None:
            with contextlib.suppress(BridgeError):
                link.belief_sub = await client.subscribe(
                    "belief", BELIEF_THROTTLE_MS, callback=lambda m: self._in(self.core.on_belief, link.key, m)
                )
        elif not wanted and link.belief_sub is not None:
            sub, link.belief_sub = link.belief_sub, None
            with contextlib.suppress(BridgeError):
                await sub.close()
            self.core.robots[link.key].particles = None

    def _in(self, handler: Callable[[str, Any, float], None], key: str, msg: Any) -> None:
        handler(key, msg, self._now())
        due = self.core.next_due()
        if due is not None and due < self._pump_at:  # the pump sleeps past it: wake it (else it comes anyway)
            self._wake.set()


def _only(args: dict[str, Any], keys: tuple[str, ...], service: str) -> None:
    unknown = [k for k in args if k not in keys]
    if unknown:
        raise ProtocolError(f"args of {service}: unknown field {unknown[0]!r}, expected {', '.join(keys)}")


__all__ = ["ViewError", "ViewServer", "static_file"]
