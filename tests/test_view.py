"""The view server (`bridge.view`): its pure core's aggregation and rate limits (no sockets), and the server
against live agents on loopback: fleet frames at bounded rates, one subscription per robot however many pages,
commands forwarded (and refused), an unreachable robot retried, bad frames from a page, the page over HTTP,
pages opening and closing without leaks, replay of a run folder."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import urllib.error
import urllib.request

import numpy as np
import pytest

from agent.agent import Agent
from agent.config import AgentConfig, Neighbour
from bridge.server import BridgeServer
from bridge.view.core import ViewCore, ViewError
from bridge.view.replay import Replay
from bridge.view.server import ViewServer, static_file
from hw.lcm_adapter import LcmAdapter
from hw.robot import MBotInterface, RobotConfig
from sim_hw.mbot import SimMBot
from sim_hw.world import World
from tests.bridge_helpers import raw_connect
from tests.hwtest_util import until

BOUNDS = (-1.5, 1.5, -1.5, 1.5)

# ---------------------------------------------------------------------------------------------- the pure core


def _core(n: int = 2) -> ViewCore:
    core = ViewCore([(i, f"ws://127.0.0.1:{9000 + i}") for i in range(n)], BOUNDS)
    for key in core.robots:
        core.on_link(key, True)
    return core


def _frames(core: ViewCore, feed, seconds: float, step: float = 0.001) -> dict[str, int]:
    """Call `feed(core, t)` and `core.due(t)` every `step` s of fake time; frames per topic."""
    counts = dict.fromkeys(core.periods, 0)
    for k in range(int(seconds / step)):
        t = k * step
        feed(core, t)
        for topic, _ in core.due(t):
            counts[topic] += 1
    return counts


def test_rates_are_bounded_however_fast_robots_send():
    """1000 poses, plans and beliefs a second per robot: at most 15 state, 4 particle and 1 status frames/s."""
    pos = np.zeros((50, 11, 2), np.float32)

    def feed(core, t):
        for key in core.robots:
            core.on_pose(key, {"t": t, "x": t, "y": 0.0, "theta": 0.0}, t)
            core.on_plan(key, {"positions": pos[0]}, t)
            core.on_belief(key, {"positions": pos}, t)
            core.on_status(key, {"mode": "running", "goal": [1.0, 0.0]}, t)

    counts = _frames(_core(), feed, 2.0)
    assert 29 <= counts["fleet/state"] <= 31  # 15 Hz over 2 s
    assert 7 <= counts["fleet/particles"] <= 9  # 4 Hz
    assert 2 <= counts["fleet/status"] <= 3  # 1 Hz


def test_nothing_new_means_no_frames_and_slow_robots_pass_through():
    core = _core()
    core.due(0.0)  # the first frames
    assert core.due(5.0) == [] and core.next_due() is None
    # a robot sending 2 poses/s: each one goes out (rate limiting never delays below the period)
    counts = _frames(
        core, lambda c, t: c.on_pose("r0", {"x": t, "y": 0, "theta": 0}, t) if abs(t * 2 % 1) < 1e-9 else None, 3.0
    )
    assert counts["fleet/state"] == 6 and counts["fleet/particles"] == 0


def test_state_frame_content_and_particles_in_mm():
    core = _core()
    core.on_pose("r0", {"t": 1.0, "x": 0.5, "y": -0.25, "theta": 1.0}, 1.0)
    core.on_plan("r0", {"positions": np.array([[0.5, -0.25], [0.6, -0.2]], np.float32)}, 1.0)
    core.on_status(
        "r0",
        {"mode": "running", "goal": [1, 0], "distance_to_goal": 0.56, "loop": {"steps": 3}, "goal_blocked_by": [1]},
        1.0,
    )
    core.on_belief("r1", {"positions": np.full((3, 4, 2), 0.1234, np.float32)}, 1.0)
    state = core.state_msg(1.5)
    r0, r1 = state["robots"]
    assert (r0["id"], r0["x"], r0["y"], r0["theta"], r0["mode"], r0["goal"]) == (0, 0.5, -0.25, 1.0, "running", [1, 0])
    assert r0["plan"].tolist() == [[0.5, -0.25], [0.6, -0.2]] and r0["pose_age_s"] == pytest.approx(0.5)
    assert r1["x"] is None and r1["mode"] == "unknown"
    (parts,) = core.particles_msg()["robots"]
    assert parts["id"] == 1 and parts["mm"].dtype == np.int32 and parts["mm"].shape == (3, 4, 2)
    assert int(parts["mm"][0, 0, 0]) == 123
    status = core.status_msg(1.0)["robots"][0]
    assert status["loop"] == {"steps": 3} and status["connected"] and status["distance_to_goal"] == 0.56
    assert status["goal_blocked_by"] == [1]  # the card's "to goal" says "blocked by 1"


def test_status_history_keeps_the_last_minute():
    """The panel's plots: one (age, distance, step median) per status, the last 60 s, ages relative to now."""
    core = _core(1)
    for t in range(90):
        core.on_status("r0", {"mode": "running", "distance_to_goal": 90 - t, "loop": {"step_ms_median": 5.0}}, t)
    hist = core.status_msg(89.0)["robots"][0]["history"]
    assert len(hist) == 61 and hist[0] == [60.0, 61.0, 5.0] and hist[-1] == [0.0, 1.0, 5.0]
    core.on_status("r0", {"mode": "stopped", "distance_to_goal": None, "loop": "odd"}, 90.0)
    assert core.status_msg(90.0)["robots"][0]["history"][-1] == [0.0, None, None]


def test_status_pose_only_without_a_pose_topic():
    """A robot without the `pose` topic (an older agent) is drawn at its status's pose; once poses arrive on the
    topic, the status's (older, 1 Hz) pose no longer moves it."""
    core = _core(1)
    core.on_status("r0", {"mode": "running", "pose": [1.0, 2.0, 0.5]}, 1.0)
    assert core.robots["r0"].pose == (1.0, 2.0, 0.5)
    core.on_pose("r0", {"x": 1.1, "y": 2.0, "theta": 0.5}, 1.1)
    core.on_status("r0", {"mode": "running", "pose": [1.0, 2.0, 0.5]}, 2.0)
    assert core.robots["r0"].pose == (1.1, 2.0, 0.5)


@pytest.mark.parametrize(
    ("method", "msg", "text"),
    [
        ("on_pose", {"x": float("nan"), "y": 0, "theta": 0}, "pose: expected finite"),
        ("on_pose", "garbage", "pose: expected finite"),
        ("on_plan", {"positions": [[0, 0, 0]]}, "plan.positions: expected an array of 2 axes ending in 2"),
        ("on_plan", {"positions": [[0, float("inf")]]}, "plan.positions: holds NaN or inf"),
        ("on_plan", [1, 2], "plan: expected a map"),
        ("on_belief", {"positions": np.zeros((5, 2), np.float32)}, "belief.positions: expected an array of 3 axes"),
        ("on_belief", {"positions": "x"}, "belief.positions"),
        ("on_status", {"goal": [0, 0]}, "status: expected a map with a 'mode' string"),
        ("on_status", {"mode": "running", "goal": [0, "a"]}, "status: goal must be null or [x, y]"),
    ],
)
def test_bad_robot_messages_are_counted_not_raised(method, msg, text):
    core = _core()
    getattr(core, method)("r0", msg, 0.0)
    r = core.robots["r0"]
    assert r.invalid == 1 and text in r.last_error
    assert r.pose is None and r.plan is None and r.particles is None and r.status == {}


def test_goal_checks_and_ids():
    core = _core(3)
    assert core.check_goal(1, 1.0, -1.0).id == 1
    assert core.check_goal("2", 0.0, 0.0).id == 2  # pages may send ids as strings
    with pytest.raises(ViewError, match=r"goal \(1.45, 0.00\) for robot 0 is outside the arena: .* x -1.40 to 1.40"):
        core.check_goal(0, 1.45, 0.0)
    with pytest.raises(ViewError, match="unknown robot 7, known robots: 0, 1, 2"):
        core.check_goal(7, 0.0, 0.0)
    with pytest.raises(ViewError, match="goal must be two finite numbers"):
        core.check_goal(0, math.nan, 0.0)
    with pytest.raises(ViewError, match="robot ids must be unique"):
        ViewCore([(1, "a"), (1, "b")])
    with pytest.raises(ViewError, match="arena bounds must be finite"):
        ViewCore([(1, "a")], (1.0, 0.0, 0.0, 1.0))
    # ids learned from the robots' info; a duplicate is refused and counted
    learn = ViewCore([(None, "ws://a"), (None, "ws://b")])
    learn.on_info("r0", {"robot_id": 4, "robot_radius": 0.2, "obstacles": [{"shape": "circle", "center": [0, 0]}]})
    learn.on_info("r1", {"robot_id": 4})
    assert learn.robots["r0"].id == 4 and learn.robots["r0"].radius == 0.2 and learn.robots["r0"].obstacles == []
    assert learn.robots["r1"].id == "ws://b" and "already taken" in learn.robots["r1"].last_error


# ---------------------------------------------------------------------------------------------- live agents

_bus = itertools.count()


async def _agents(n: int, token: str | None = None):
    """n agents on loopback, each with its simulated MBot, all neighbours of each other; returns (agents, close)."""
    servers = []
    for _ in range(n):  # ports first, so that each config can name its neighbours
        s = BridgeServer("127.0.0.1", 0)
        await s.start()
        servers.append(s.port)
        await s.stop()
    agents, closers = [], []
    for i in range(n):
        nbs = tuple(Neighbour(j, f"ws://127.0.0.1:{servers[j]}") for j in range(n) if j != i)
        cfg = AgentConfig(
            robot_id=i, bridge_port=servers[i], token=token, goal=None, neighbours=nbs, lcm_url="memq://x",
            obstacles=(),
        )  # fmt: skip
        adapter = LcmAdapter(f"memq://view-test-{next(_bus)}")
        world = World(dt=1 / 25)
        SimMBot(adapter, robot_id=i, start=(-0.5 + i, 0.0, 0.0), world=world)
        stop = asyncio.Event()
        world_task = asyncio.create_task(world.run(stop=stop))
        robot = MBotInterface(adapter, RobotConfig(max_linear=cfg.max_speed))
        await robot.start()
        agent = Agent(cfg, robot)
        await agent.start()
        agents.append(agent)

        async def close(agent=agent, robot=robot, stop=stop, world_task=world_task, adapter=adapter):
            await agent.close()
            await robot.close()
            stop.set()
            await world_task
            adapter.close()

        closers.append(close)

    async def close_all():
        for c in closers:
            await c()

    return agents, close_all


class Page:
    """A page's side of the protocol, over a raw websocket in JSON: what view.js does."""

    def __init__(self, ws):
        self.ws, self.latest, self.counts, self.other = ws, {}, {}, []
        self._ids = itertools.count(1)
        self._task = asyncio.create_task(self._read())
        self._waiting: dict[str, asyncio.Future] = {}

    @classmethod
    async def open(cls, url: str) -> Page:
        return cls(await raw_connect(url))

    async def _read(self):
        async for data in self.ws:
            assert isinstance(data, str)  # a JSON page only ever gets text frames
            f = json.loads(data)
            if f["op"] == "publish":
                self.latest[f["topic"]] = f["msg"]
                self.counts[f["topic"]] = self.counts.get(f["topic"], 0) + 1
            elif f.get("id") in self._waiting:
                self._waiting.pop(f["id"]).set_result(f)
            else:
                self.other.append(f)

    async def send(self, frame):
        await self.ws.send(frame if isinstance(frame, str) else json.dumps(frame))

    async def call(self, service, args=None):
        rid = f"c{next(self._ids)}"
        fut = asyncio.get_running_loop().create_future()
        self._waiting[rid] = fut
        await self.send({"op": "call_service", "service": service, "args": args or {}, "id": rid})
        return await asyncio.wait_for(fut, 10)

    async def subscribe(self, *topics):
        for t in topics:
            await self.send({"op": "subscribe", "topic": t})

    async def close(self):
        await self.ws.close()
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)


def _state(page: Page) -> dict:
    return page.latest.get("fleet/state", {"robots": [{"connected": False}]})


def _robot_subscribers(agent: Agent) -> dict[str, int]:
    """How many connections subscribe to each of the agent's topics."""
    return {t: agent.server.subscribers(t) for t in ("pose", "plan", "belief")}


async def test_live_agents_fleet_frames_one_subscription_and_commands():
    agents, close_agents = await _agents(2, token="s3cret")
    urls = [(None, a.server.url) for a in agents]  # ids learned from the robots' info
    view = ViewServer(urls, port=0, robot_token="s3cret", token="s3cret", bounds=BOUNDS)
    await view.start()
    pages = []
    try:
        pages = [await Page.open(view.server.url) for _ in range(5)]
        for pg in pages:
            await pg.subscribe("fleet/state", "fleet/status")
        scene = await pages[0].call("scene")
        assert scene["result"] and scene["values"]["bounds"] == list(BOUNDS)
        assert scene["values"]["auth_required"] is True
        await until(lambda: all(r["connected"] and r.get("x") is not None for r in _state(pages[0])["robots"]))
        state = pages[0].latest["fleet/state"]
        assert [r["id"] for r in state["robots"]] == [0, 1]
        assert state["robots"][1]["x"] == pytest.approx(0.5, abs=0.05) and state["robots"][0]["radius"] == 0.1025
        # five pages, one subscriber per robot topic; no beliefs asked while no page shows particles
        await until(lambda: all(len(a.clients) == 1 for a in agents))  # the agents hear each other
        for a in agents:
            assert _robot_subscribers(a) == {"pose": 1, "plan": 2, "belief": 1}  # belief, 1 plan: the other agent
        await pages[1].subscribe("fleet/particles")
        await until(lambda: all(_robot_subscribers(a)["belief"] == 2 for a in agents), 5)

        # commands need the token on the view; then they reach the robot
        refused = await pages[0].call("goal", {"robot": 0, "x": 0.0, "y": 0.5})
        assert refused["op"] == "status" and "not authenticated" in refused["msg"]
        await pages[0].send({"op": "auth", "token": "s3cret"})
        ok = await pages[0].call("goal", {"robot": 0, "x": 0.0, "y": 0.5})
        assert ok["result"] is True and ok["values"]["goal"] == [0.0, 0.5]
        assert agents[0].goal == (0.0, 0.5)
        outside = await pages[0].call("goal", {"robot": 1, "x": 3.0, "y": 0.0})
        assert outside["result"] is False and "outside the arena" in outside["values"]["error"]
        assert agents[1].goal is None
        await pages[0].call("resume", {"robot": "all"})
        await until(lambda: agents[0].mode == "running", 15)
        await until(lambda: pages[1].latest.get("fleet/particles", {}).get("robots"), 5)
        (parts,) = [r for r in pages[1].latest["fleet/particles"]["robots"] if r["id"] == 0]
        assert np.asarray(parts["mm"]).shape == (50, 11, 2)
        stopped = await pages[0].call("stop", {"robot": 0})
        assert stopped["values"] == {"modes": {"0": "stopped"}} and agents[0].mode == "stopped"
        assert tuple(agents[0].robot.last_command) == (0.0, 0.0, 0.0)
        bad_args = await pages[0].call("stop", {"robot": 0, "speed": 2})
        assert "unknown field 'speed'" in bad_args["msg"]

        # rates: over 2 s a page gets at most 15 state and 1 status frames a second
        before = dict(pages[2].counts)
        await asyncio.sleep(2.0)
        assert pages[2].counts["fleet/state"] - before["fleet/state"] <= 31
        assert pages[2].counts["fleet/status"] - before["fleet/status"] <= 3
        assert (
            pages[2].counts["fleet/state"] - before["fleet/state"] >= 10
        )  # the robot publishes poses at its tracker's 12 Hz

        # malformed frames from a page: status errors, the connection and the others stay up
        for bad in ("{", "[1]", json.dumps({"op": "explode", "id": 1}), json.dumps({"op": "subscribe", "id": 2})):
            await pages[3].send(bad)
        await asyncio.sleep(0.3)
        assert len([f for f in pages[3].other if f["op"] == "status" and f["level"] == "error"]) == 4
        assert (await pages[3].call("scene"))["result"] is True

        # robots that went away: shown as disconnected, and a command to one fails with the reason
        await close_agents()
        agents = []
        await until(lambda: not any(r["connected"] for r in pages[0].latest["fleet/state"]["robots"]), 10)
        gone = await pages[0].call("goal", {"robot": 1, "x": 0.0, "y": 0.0})
        assert gone["result"] is False and "robot 1" in gone["values"]["error"]
        assert pages[0].latest["fleet/state"]["robots"][1]["mode"] == "disconnected"
    finally:
        for pg in pages:
            await pg.close()
        await view.stop()
        if agents:
            await close_agents()


async def test_unreachable_robot_is_retried_and_a_hundred_pages_leak_nothing():
    """A robot that is not up yet shows as disconnected with the reason, and connects once it comes up; 100
    pages opening and closing leave no connection, subscription or queued byte behind."""
    probe = BridgeServer("127.0.0.1", 0)
    await probe.start()
    port = probe.port
    await probe.stop()
    view = ViewServer([(3, f"ws://127.0.0.1:{port}")], port=0)
    await view.start()
    robot = None
    try:
        page = await Page.open(view.server.url)
        await page.subscribe("fleet/state", "fleet/status")
        await until(lambda: page.latest.get("fleet/status", {}).get("robots", [{}])[0].get("link_error"), 5)
        st = page.latest["fleet/status"]["robots"][0]
        assert st["connected"] is False and "cannot connect" in st["link_error"] and st["mode"] == "disconnected"
        robot = BridgeServer("127.0.0.1", port, info={"robot_id": 3})
        for topic in ("pose", "plan", "belief"):
            robot.add_topic(topic, "x")
        robot.add_service("status", lambda a: {"mode": "running", "goal": [0.2, 0.1]})
        await robot.start()
        await until(lambda: page.latest["fleet/state"]["robots"][0]["connected"], 10)
        robot.publish("pose", {"t": 0, "x": 0.3, "y": 0.2, "theta": 0.1})
        await until(lambda: page.latest["fleet/state"]["robots"][0]["x"] == 0.3, 5)
        assert page.latest["fleet/state"]["robots"][0]["goal"] == [0.2, 0.1]
        robot.publish("pose", {"t": 0, "x": "nan?", "y": 0.2, "theta": 0.1})  # a bad message: counted, shown
        await until(lambda: (page.latest["fleet/status"]["robots"][0]["invalid"] or 0) >= 1, 5)
        await page.close()

        for _ in range(100):
            pg = await Page.open(view.server.url)
            await pg.subscribe("fleet/state", "fleet/particles", "fleet/status")
            await pg.call("scene")
            await pg.close()
        await until(lambda: view.server.clients == 0, 5)
        assert view.server.stats()["total_queued_bytes"] == 0
        assert robot.subscribers("pose") == 1  # still one subscriber at the robot
    finally:
        await view.stop()
        if robot is not None:
            await robot.stop()


async def test_page_over_http_on_the_same_port():
    view = ViewServer([(0, "ws://127.0.0.1:9")], port=0)
    await view.start()
    try:
        base = view.url

        def get(path):
            with urllib.request.urlopen(base + path, timeout=5) as resp:
                return resp.status, resp.headers["Content-Type"], resp.read()

        loop = asyncio.get_running_loop()
        status, kind, body = await loop.run_in_executor(None, get, "")
        assert status == 200 and kind.startswith("text/html") and b'id="map"' in body
        status, kind, body = await loop.run_in_executor(None, get, "view.js")
        assert kind.split(";")[0] in ("text/javascript", "application/javascript") and b"steinswarmView" in body
        assert (await loop.run_in_executor(None, get, "view.css"))[2] == static_file("view.css")
        with pytest.raises(urllib.error.HTTPError) as err:
            await loop.run_in_executor(None, get, "../pyproject.toml")
        assert err.value.code == 404 and b"the page is at /" in err.value.read()
        err.value.close()
        page = await Page.open(view.server.url)  # and the websocket on the same port
        assert (await page.call("scene"))["values"]["robots"][0]["id"] == 0
        await page.close()
    finally:
        await view.stop()


def test_page_has_no_third_party_or_remote_resources():
    """Plain files, no CDN, nothing fetched from elsewhere (works offline)."""
    html = static_file("view.html").decode()
    js = static_file("view.js").decode()
    for text in (html, js, static_file("view.css").decode()):
        assert "http://" not in text and "https://" not in text and "//cdn" not in text
    assert '<script src="view.js">' in html and "import " not in js


def test_replay_of_a_run_folder(tmp_path):
    """A run folder's LCM logs (SLAM_POSE) and configs become tracks; the play head interpolates."""
    import lcm

    from hw.mbot_lcm_msgs import pose2D_t

    for rid in (0, 1):
        log = lcm.EventLog(str(tmp_path / f"robot{rid}.lcmlog"), "w", overwrite=True)
        for k in range(11):
            m = pose2D_t()
            m.x, m.y, m.theta = 0.1 * k, float(rid), 0.0
            log.write_event(1_000_000 * (100 + k), "SLAM_POSE", m.encode())
            log.write_event(1_000_000 * (100 + k), "MBOT_ODOMETRY", b"ignored")
        log.close()
        (tmp_path / f"robot{rid}.toml").write_text(f"robot_id = {rid}\ngoal = [1.0, {rid}.0]\n")
    (tmp_path / "scene.json").write_text(json.dumps({"bounds": [-2, 2, -2, 2]}))
    rp = Replay.load(tmp_path)
    assert rp.duration == pytest.approx(10.0) and rp.bounds == (-2, 2, -2, 2)
    assert rp.pose_at(1, 5.5)[:2] == pytest.approx((0.55, 1.0))
    core = ViewCore(rp.robots(), rp.bounds)
    rp.play(0.0)
    rp.feed(core, 5.0)
    assert core.robots["r0"].pose[0] == pytest.approx(0.5) and core.robots["r0"].goal == [1.0, 0.0]
    rp.pause(6.0)
    rp.seek(10.0, 7.0)
    rp.feed(core, 100.0)
    assert core.robots["r1"].pose[0] == pytest.approx(1.0) and core.robots["r1"].mode == "arrived"
    from bridge.view.replay import ReplayError

    (tmp_path / "empty").mkdir()
    with pytest.raises(ReplayError, match=r"no robotN\.lcmlog files"):
        Replay.load(tmp_path / "empty")
    with pytest.raises(ReplayError, match="does not exist"):
        Replay.load(tmp_path / "nothing")


@pytest.mark.parametrize(
    ("argv", "fleet", "text"),
    [
        (["view"], None, "give robot URLs, --fleet FILE, --discover or --replay DIR (exactly one of them)"),
        (["view", "ws://a", "--replay", "x"], None, "exactly one of them"),
        (["view", "--fleet", "F"], "[[robot]]\nid = 1\n", "robot[0].url must be a bridge URL"),
        (["view", "--fleet", "F"], "[[robot]]\nid = -1\nurl = 'ws://a'\n", "robot[0].id must be a non-negative"),
        (["view", "--fleet", "F"], "[[robot]]\nid = 1\nurl = 'a'\n[[robot]]\nid = 1\nurl = 'b'\n", "appears twice"),
        (["view", "--fleet", "F"], "robot = 3\n", "has no [[robot]] entries"),
        (["view", "--fleet", "F"], "[[robot\n", "is not valid TOML"),
        (["view", "--fleet", "nope.toml"], None, "cannot read nope.toml"),
        (["view", "--replay", "nope"], None, "replay folder 'nope' does not exist"),
        (["view", "ws://a", "--port", "70000"], None, "--port must be 0 to 65535"),
        (["swarm", "--view", "--runs", "2"], None, "--view watches one run: leave out --runs"),
    ],
)
def test_command_line_errors(argv, fleet, text, tmp_path, capsys, monkeypatch):
    """Bad arguments and fleet files: one line `error: ...` naming what was expected, exit status 2."""
    from steinswarm.cli import main

    monkeypatch.chdir(tmp_path)
    if fleet is not None:
        (tmp_path / "F").write_text(fleet)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and text in err and err.count("\n") == 1


def test_fleet_file_and_bounds_parse(tmp_path):
    from bridge.view.cli import _bounds, load_fleet

    (tmp_path / "f.toml").write_text('[[robot]]\nid = 2\nurl = "ws://r2:9090"\n\n[[robot]]\nid = 5\nurl = "r5"\n')
    assert load_fleet(tmp_path / "f.toml") == [(2, "ws://r2:9090"), (5, "r5")]
    assert _bounds("-1.5,1.5,-2,2") == (-1.5, 1.5, -2.0, 2.0)


def test_the_page_is_in_the_built_wheel(tmp_path):
    """The page's files are package data: a wheel built from the tree holds them next to the view's modules."""
    import glob
    import subprocess
    import sys
    import zipfile

    from agent.launcher import REPO_ROOT

    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), "."]
    try:  # the installed setuptools builds it offline; else pip fetches one (build isolation)
        import setuptools

        if int(setuptools.__version__.split(".")[0]) >= 68:
            cmd.insert(5, "--no-build-isolation")
    except ImportError:
        pass
    subprocess.run(cmd, cwd=REPO_ROOT, check=True, capture_output=True, timeout=120)
    (wheel,) = glob.glob(str(tmp_path / "steinswarm-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("view.html", "view.js", "view.css"):
        assert f"bridge/view/static/{name}" in names
