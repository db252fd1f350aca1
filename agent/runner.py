"""Run one agent process: on a robot (LCM to the real MBot), or with its simulated MBot in-process (loopback).

With `sim_start` the process also holds a `SimMBot` in its own `World` on the agent's LCM bus (use a `memq://`
URL), steps it in real time, and adds a loopback-only topic `true_pose` (the simulator's ground truth at every
25 Hz tick, five ticks a message: `sim_hw.truth`) that the swarm monitor watches. `record` writes the process's
LCM traffic to an LCM log.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from pathlib import Path

from agent.agent import Agent
from agent.config import AgentConfig

log = logging.getLogger("agent.runner")


async def run_agent(
    config: AgentConfig,
    *,
    sim_start: tuple[float, float, float] | None = None,
    record: str | None = None,
    ready_file: str | None = None,
    sim_seed: int = 0,
) -> int:
    from hw.lcm_adapter import LcmAdapter
    from hw.record import LcmRecorder
    from hw.robot import MBotInterface, RobotConfig

    adapter = LcmAdapter(config.lcm_url)
    recorder = LcmRecorder(adapter, record, overwrite=True) if record else None
    world = sim = None
    if sim_start is not None:
        from sim_hw.mbot import SimConfig, SimMBot
        from sim_hw.world import Circle, Rect, World

        obstacles = []
        for ob in config.obstacles:
            if ob.shape == "rectangle":
                (cx, cy), (w, h) = ob.center, ob.size
                obstacles.append(Rect(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
            else:
                obstacles.append(Circle(ob.center[0], ob.center[1], ob.radius))
        # no trajectory kept: the truth goes out on the true_pose topic, and a kept one grows with the run (a few MB
        # per agent in the 10-minute soak)
        world = World(dt=1 / 25, obstacles=obstacles, record_every=None)
        sim = SimMBot(adapter, SimConfig(seed=sim_seed), robot_id=config.robot_id, start=sim_start, world=world)
    robot_cfg = RobotConfig(
        kinematics=config.kinematics,
        pose_source=config.pose_source,
        pose_extrapolation_s=config.pose_extrapolation,
        max_linear=config.max_speed,
        stale_pose_s=0.5,
        command_timeout_s=0.5,
    )
    stop_sim = asyncio.Event()
    tasks: list[asyncio.Task] = []
    async with MBotInterface(adapter, robot_cfg) as robot:
        agent = Agent(config, robot)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, agent.shutdown)
        if sim is not None:
            from sim_hw.truth import TRUTH_TOPIC, TRUTH_TYPE, TruthFeed

            agent.server.add_topic(TRUTH_TOPIC, TRUTH_TYPE, description="simulator ground truth, 5 ticks a message")
            TruthFeed(world, config.robot_id, lambda msg: agent.server.publish(TRUTH_TOPIC, msg))
            tasks.append(asyncio.create_task(world.run(stop=stop_sim), name="sim-world"))
        try:

            def started(a: Agent) -> None:
                if ready_file:  # written whole, then renamed: a watcher never reads a half-written port
                    tmp = Path(f"{ready_file}.tmp")
                    tmp.write_text(f"{a.server.port}\n")
                    tmp.replace(ready_file)
                log.info("agent %d on %s", config.robot_id, a.server.url)

            await agent.run(started)
        except Exception:
            log.exception("agent %d failed", config.robot_id)
            return 1
        finally:
            stop_sim.set()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if recorder is not None:
                recorder.close()
    adapter.close()
    return 0
