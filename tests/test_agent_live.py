"""The agent in one process over real loopback sockets and an in-process LCM bus with a simulated MBot:
token on commanding services, status and belief services, bad beliefs from a neighbour, stale neighbours."""

from __future__ import annotations

import asyncio
import gc
import itertools

import numpy as np
import pytest

from agent import summary as sm
from agent.agent import Agent
from agent.config import AgentConfig, Neighbour
from bridge.client import BridgeClient, RequestRefused, ServiceFailed
from bridge.server import BridgeServer
from hw.lcm_adapter import LcmAdapter
from hw.robot import MBotInterface, RobotConfig
from sim_hw.mbot import SimMBot
from sim_hw.world import World
from tests.hwtest_util import until

_bus = itertools.count()


async def _run_agent(cfg: AgentConfig, start=(0.0, 0.0, 0.0)):
    adapter = LcmAdapter(f"memq://agent-test-{next(_bus)}")
    world = World(dt=1 / 25)
    sim = SimMBot(adapter, robot_id=cfg.robot_id, start=start, world=world)
    stop = asyncio.Event()
    world_task = asyncio.create_task(world.run(stop=stop))
    robot = MBotInterface(adapter, RobotConfig(max_linear=cfg.max_speed))
    await robot.start()
    agent = Agent(cfg, robot)
    await agent.start()

    async def close():
        await agent.close()
        await robot.close()
        stop.set()
        await world_task
        adapter.close()

    return agent, sim, close


async def test_commands_need_the_token():
    """goal/stop/resume without the token are refused; with it they work; status and belief stay readable."""
    cfg = AgentConfig(robot_id=0, bridge_port=0, token="s3cret", goal=None, lcm_url="memq://x")
    agent, sim, close = await _run_agent(cfg)
    # started: what lives as long as the agent is out of the cyclic collector's view (`gc.freeze`)
    assert gc.get_freeze_count() > 0 and not any(o is agent.core for o in gc.get_objects())
    try:
        async with BridgeClient(agent.server.url) as anon:
            with pytest.raises(RequestRefused, match="not authenticated"):
                await anon.call("goal", {"x": 1.0, "y": 0.0})
            with pytest.raises(RequestRefused, match="not authenticated"):
                await anon.call("resume")
            assert (await anon.call("status"))["mode"] == "no goal"
            assert agent.goal is None
        async with BridgeClient(agent.server.url, token="s3cret") as op:
            assert await op.call("goal", {"x": 0.5, "y": 0.0}) == {"goal": [0.5, 0.0]}
            await until(lambda: agent.summary is not None and agent.plan is not None)
            belief = sm.decode(await op.call("belief"), cfg.planner.particles)
            assert belief.robot_id == 0 and belief.positions.shape == (50, 11, 2)
            plan = await op.call("plan")
            assert plan["positions"].shape == (11, 2)
            await until(lambda: sim.true_pose[0] > 0.3)  # drives towards the goal
            assert (await op.call("stop"))["mode"] == "stopped"
            await asyncio.sleep(0.3)
            x = sim.true_pose[0]
            await asyncio.sleep(0.3)
            assert abs(sim.true_pose[0] - x) < 1e-6  # stopped means stopped
            assert tuple(agent.robot.last_command) == (0.0, 0.0, 0.0)
            await op.call("resume")
            await until(lambda: agent.mode == "arrived")
            assert abs(sim.true_pose[0] - 0.5) < 0.1
            st = await op.call("status")
            assert st["mode"] == "arrived" and st["loop"]["steps"] > 0
    finally:
        await close()


async def test_bad_beliefs_are_dropped_and_counted():
    """A neighbour publishing malformed beliefs (and a wrong robot id) costs counts, never the agent; a valid
    belief after them is used."""
    fake = BridgeServer("127.0.0.1", 0)
    fake.add_topic("belief", "steinswarm/BeliefSummary")
    await fake.start()
    from agent.config import CommSettings

    cfg = AgentConfig(
        robot_id=0,
        bridge_port=0,
        goal=(1.0, 0.0),
        neighbours=(Neighbour(1, fake.url),),
        lcm_url="memq://x",
        comm=CommSettings(far_period=0.0),  # every message at full rate, not one per 2 s until it is near
    )
    agent, _, close = await _run_agent(cfg)
    try:
        await until(lambda: agent.clients.get(1) is not None)
        await asyncio.sleep(0.1)
        pos = np.zeros((50, 11, 2), np.float32) + np.array([0.5, 0.0], np.float32)  # 0.5 m ahead
        good = sm.BeliefSummary(
            1, 1, agent.clock(), 0.25, pos,
            np.zeros(50, np.float32), np.zeros((1, 50), np.float32), np.array([0]),
        )  # fmt: skip
        bad_shape = dict(sm.encode(good), positions=np.zeros((50, 9, 3), np.float32))
        for msg in ("garbage", {"robot_id": 1}, bad_shape):
            fake.publish("belief", msg)
            await asyncio.sleep(0.05)
        fake.publish("belief", dict(sm.encode(good), robot_id=2))
        await asyncio.sleep(0.05)
        link = agent.links[0]
        await until(lambda: link.invalid == 4)
        assert "claims robot id 2" in link.last_error
        assert link.latest is None
        fake.publish("belief", sm.encode(good))
        await until(lambda: link.latest is not None)
        await until(lambda: link.used)  # fresh and within the comm radius: planned with
        assert agent.status()["neighbours"][0]["invalid"] == 4
    finally:
        await close()
        await fake.stop()


async def test_a_neighbours_tracked_plan_is_kept_and_a_bad_one_counted():
    """The agent also subscribes to each neighbour's small `plan` topic (where a far robot is when it dies); a
    valid plan is kept, a bad one counted like a bad belief. A neighbour without the topic is still used (the
    test above)."""
    fake = BridgeServer("127.0.0.1", 0)
    fake.add_topic("belief", "steinswarm/BeliefSummary")
    fake.add_topic("plan", "steinswarm/Plan")
    await fake.start()
    cfg = AgentConfig(robot_id=0, bridge_port=0, neighbours=(Neighbour(1, fake.url),), lcm_url="memq://x")
    agent, _, close = await _run_agent(cfg)
    try:
        await until(lambda: agent.clients.get(1) is not None)  # set once both subscriptions are confirmed
        link = agent.links[0]
        fake.publish("plan", {"seq": 1, "t0": 5.0, "dt": 0.25, "positions": np.zeros((11, 3), np.float32)})
        await until(lambda: link.invalid == 1)
        assert "expected (J, 2)" in link.last_error and link.track is None
        path = np.stack([np.linspace(0.0, 1.0, 11), np.zeros(11)], -1).astype(np.float32)
        fake.publish("plan", {"seq": 2, "t0": 5.0, "dt": 0.25, "positions": path})
        await until(lambda: link.track is not None)
        np.testing.assert_allclose(link.track.at(np.array([5.0, 5.125, 9.0])), [[0, 0], [0.05, 0], [1, 0]])
    finally:
        await close()
        await fake.stop()


async def test_stale_policy():
    """An old summary is absent under "absent", used as a constant-velocity prediction under "predict"."""
    from agent.config import CommSettings

    for policy, used in (("absent", False), ("predict", True)):
        cfg = AgentConfig(
            robot_id=0,
            bridge_port=0,
            neighbours=(Neighbour(1, "ws://127.0.0.1:9"),),
            comm=CommSettings(stale_policy=policy, max_summary_age=1.0),
            lcm_url="memq://x",
        )
        agent, _, close = await _run_agent(cfg)
        try:
            now = agent.clock()
            s = sm.BeliefSummary(
                1, 3, now - 1.5, 0.25, np.zeros((50, 11, 2), np.float32), np.zeros(50, np.float32),
                np.zeros((1, 50), np.float32), np.array([0]),
            )  # fmt: skip
            agent.links[0].latest = s
            sums, _, predict = agent.select_neighbours(now)
            assert (len(sums) == 1) is used
            if used:
                assert predict == [True]
        finally:
            await close()


async def test_goals_outside_the_arena_or_in_an_obstacle_are_refused():
    """The goal service refuses a goal outside the arena (with the robot's radius), inside an obstacle or not
    finite, saying why; the robot keeps its goal and an accepted goal still works."""
    from agent.config import ObstacleSpec

    box = ObstacleSpec("rectangle", (1.0, 0.0), size=(0.4, 0.4))
    cfg = AgentConfig(
        robot_id=0, bridge_port=0, token="t", goal=(0.5, 0.5), lcm_url="memq://arena", arena=(-1.5, 1.5, -1.5, 1.5),
        obstacles=(box,),
    )  # fmt: skip
    agent, _sim, close = await _run_agent(cfg)
    try:
        async with BridgeClient(agent.server.url, token="t") as op:
            with pytest.raises(ServiceFailed, match=r"outside the arena: the robot's centre must stay within x -1.40"):
                await op.call("goal", {"x": 1e9, "y": 0.0})
            with pytest.raises(ServiceFailed, match=r"within the robot's radius \(0.1025 m\) of the rectangle"):
                await op.call("goal", {"x": 1.25, "y": 0.1})
            with pytest.raises(RequestRefused, match="expected a finite number"):  # the bridge's schema, first
                await op.call("goal", {"x": float("nan"), "y": 0.0})
            assert agent.goal == (0.5, 0.5)
            assert await op.call("goal", {"x": -1.0, "y": 1.0}) == {"goal": [-1.0, 1.0]}
    finally:
        await close()
