"""`steinswarm sim`: run one simulated MBot as its own process (argparse only here)."""

from __future__ import annotations

import argparse
import os

DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run a simulated MBot behind the real MBot LCM channels",
        description=(
            "Simulate one MBot board plus SLAM: obeys MBOT_VEL_CMD (latched), publishes MBOT_ODOMETRY, "
            "MBOT_VEL, SLAM_POSE and MBOT_TIMESYNC. Each simulated robot needs its own LCM bus, as each real "
            "MBot has one (e.g. a different udpm port per robot). Runs in real time until Ctrl-C, SIGTERM "
            "or --duration."
        ),
    )
    p.add_argument("--lcm", default=DEFAULT_URL, metavar="URL", help=f"LCM URL (default {DEFAULT_URL})")
    p.add_argument("--id", type=int, default=0, help="robot id (selects the noise stream; default 0)")
    p.add_argument(
        "--start",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "THETA"),
        help="true start pose in the world frame (m, m, rad)",
    )
    p.add_argument("--kinematics", choices=("omni", "differential"), default="omni")
    p.add_argument("--rate", type=float, default=25.0, help="control/odometry rate in Hz (default 25)")
    p.add_argument("--slam-rate", type=float, default=10.0, help="SLAM_POSE rate in Hz (default 10; 0 = off)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--actuation-scale", type=float, default=0.0, help="relative std of realized velocity")
    p.add_argument("--actuation-additive", type=float, default=0.0, help="additive velocity std (m/s, rad/s)")
    p.add_argument("--odometry-drift", type=float, default=0.0, help="odometry velocity error std (m/s, rad/s)")
    p.add_argument("--slam-xy-std", type=float, default=0.0, help="SLAM position noise std (m)")
    p.add_argument("--slam-theta-std", type=float, default=0.0, help="SLAM heading noise std (rad)")
    p.add_argument("--command-latency", type=float, default=0.0, help="s before a command takes effect")
    p.add_argument("--slam-latency", type=float, default=0.0, help="s between a pose and its SLAM_POSE")
    p.add_argument("--duration", type=float, help="exit after this many seconds")
    p.add_argument("--status-every", type=float, default=0.0, help="print the true pose every S seconds")
    p.add_argument("--record", metavar="PATH", help="record this process's LCM traffic to an LCM log file")
    p.add_argument("--trajectory-out", metavar="CSV", help="write the true trajectory (t,x,y,theta) on exit")
    p.add_argument(
        "--truth-port",
        type=int,
        metavar="PORT",
        help="also serve the ground truth as a `true_pose` topic (every tick, 5 ticks a message) on a bridge at "
        "127.0.0.1:PORT (0: any free port), what the loopback swarm's monitor watches; it lives on when the robot's "
        "agent dies",
    )
    p.add_argument(
        "--token",
        default=os.environ.get("STEINSWARM_TOKEN"),
        help="the truth bridge's token (default $STEINSWARM_TOKEN; none: anyone on the machine may read it)",
    )
    p.set_defaults(handler=_sim)


def _sim(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    import numpy as np

    from hw.lcm_adapter import LcmAdapter
    from hw.record import LcmRecorder
    from sim_hw.mbot import NoiseConfig, SimConfig, SimMBot
    from sim_hw.world import World

    async def main() -> int:
        noise = NoiseConfig(
            actuation_scale=args.actuation_scale,
            actuation_additive=args.actuation_additive,
            odometry_drift=args.odometry_drift,
            slam_xy_std=args.slam_xy_std,
            slam_theta_std=args.slam_theta_std,
            command_latency_s=args.command_latency,
            slam_latency_s=args.slam_latency,
        )
        config = SimConfig(
            kinematics=args.kinematics,
            control_hz=args.rate,
            slam_hz=args.slam_rate,
            seed=args.seed,
            noise=noise,
        )
        adapter = LcmAdapter(args.lcm)
        try:
            # the true trajectory is kept only to be written (it grows with the run)
            world = World(dt=1.0 / config.control_hz, record_every=1 if args.trajectory_out else None)
            sim = SimMBot(adapter, config, robot_id=args.id, start=tuple(args.start), world=world)
            recorder = LcmRecorder(adapter, args.record, overwrite=True) if args.record else None
        except BaseException:
            adapter.close()
            raise
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        print(f"sim: robot {args.id} ({args.kinematics}) on {args.lcm}, {args.rate} Hz", flush=True)

        async def status() -> None:
            while args.status_every > 0:
                await asyncio.sleep(args.status_every)
                x, y, th = sim.true_pose
                print(
                    f"sim: t={sim.world.t:.2f} pose=({x:.3f}, {y:.3f}, {th:.3f}) cmd={tuple(sim.latched)}",
                    flush=True,
                )

        reporter = asyncio.create_task(status())
        truth = None if args.truth_port is None else await _truth_server(sim, args.truth_port, args.token)
        try:
            await sim.run(duration=args.duration, stop=stop)
        finally:
            reporter.cancel()
            if truth is not None:
                await truth()
            if recorder is not None:
                recorder.close()
            if args.trajectory_out:
                np.savetxt(
                    args.trajectory_out,
                    sim.world.trajectory(args.id),
                    delimiter=",",
                    header="t,x,y,theta",
                    comments="",
                )
            sim.close()
            adapter.close()
        x, y, th = sim.true_pose
        print(
            f"sim: stopped at t={sim.world.t:.2f} s, true pose ({x:.4f}, {y:.4f}, {th:.4f}), "
            f"{sim.commands_received} commands, {sim.rejected_commands} rejected",
            flush=True,
        )
        return 0

    return asyncio.run(main())


async def _truth_server(sim, port: int, token: str | None):
    """Serve `sim`'s true pose at every world tick, five ticks a message (`sim_hw.truth`), as the `true_pose`
    topic of a bridge on 127.0.0.1:`port`; returns the coroutine function that stops it."""
    from bridge.server import BridgeServer
    from sim_hw.truth import TRUTH_TOPIC, TRUTH_TYPE, TruthFeed

    server = BridgeServer("127.0.0.1", port, token=token, info={"role": "simulated MBot ground truth"})
    server.add_topic(TRUTH_TOPIC, TRUTH_TYPE, description="simulator ground truth, 5 ticks a message")
    await server.start()
    print(f"sim: ground truth on {server.url}", flush=True)
    TruthFeed(sim.world, sim.robot_id, lambda msg: server.publish(TRUTH_TOPIC, msg))

    async def stop() -> None:
        await server.stop()

    return stop
