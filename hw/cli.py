"""Subcommands of the hardware layer: `steinswarm drive` and `steinswarm watchdog` (argparse only here)."""

from __future__ import annotations

import argparse

DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"  # same as hw.channels.MBOT_LCM_URL (kept import-free)


def register(subparsers: argparse._SubParsersAction) -> None:
    drive = subparsers.add_parser(
        "drive",
        help="drive an MBot (real or simulated) at a constant velocity for a while, then stop",
        description=(
            "Send a constant velocity on MBOT_VEL_CMD through the robot interface (limits, deadman, "
            "heartbeat), then a zero twist. Prints the start and end pose as JSON. Ctrl-C stops the robot."
        ),
    )
    drive.add_argument("--lcm", default=DEFAULT_URL, metavar="URL", help=f"LCM URL (default {DEFAULT_URL})")
    drive.add_argument("--vx", type=float, default=0.0, help="m/s (body x forward, or world x with --frame world)")
    drive.add_argument("--vy", type=float, default=0.0, help="m/s (body y left, or world y)")
    drive.add_argument("--wz", type=float, default=0.0, help="rad/s, counter-clockwise")
    drive.add_argument("--frame", choices=("body", "world"), default="body", help="frame of vx, vy (default body)")
    drive.add_argument("--duration", type=float, default=1.0, help="seconds to drive (default 1)")
    drive.add_argument("--rate", type=float, default=10.0, help="command rate in Hz (default 10)")
    drive.add_argument("--kinematics", choices=("omni", "differential"), default="omni")
    drive.add_argument("--pose-source", choices=("slam", "odometry"), default="slam")
    drive.add_argument("--max-linear", type=float, default=0.6, help="m/s limit (default 0.6)")
    drive.add_argument("--max-angular", type=float, default=2.0, help="rad/s limit (default 2)")
    drive.add_argument("--stale-pose", type=float, default=0.5, help="s without pose before stopping (default 0.5)")
    drive.add_argument("--no-pose", action="store_true", help="drive without waiting for or checking a pose")
    drive.add_argument("--wait-pose", type=float, default=5.0, help="s to wait for the first pose (default 5)")
    drive.add_argument("--settle", type=float, default=0.3, help="s to wait after stopping before reading the pose")
    drive.add_argument("--record", metavar="PATH", help="record this process's LCM traffic to an LCM log file")
    drive.set_defaults(handler=_drive)

    wd = subparsers.add_parser(
        "watchdog",
        help="zero MBOT_VEL_CMD when the agent's heartbeat stops (run next to the agent)",
        description=(
            "The MBot board latches the last velocity command. This process listens to the agent's heartbeat "
            "and publishes a zero twist when none arrived for --timeout seconds, so a robot whose agent was "
            "killed (kill -9) stops. It arms at the first heartbeat and re-arms when heartbeats return."
        ),
    )
    wd.add_argument("--lcm", default=DEFAULT_URL, metavar="URL", help=f"LCM URL (default {DEFAULT_URL})")
    wd.add_argument("--timeout", type=float, default=0.5, help="s without heartbeat before zeroing (default 0.5)")
    wd.add_argument("--heartbeat-channel", default="STEINSWARM_HEARTBEAT")
    wd.add_argument("--command-channel", default="MBOT_VEL_CMD")
    wd.add_argument("--duration", type=float, help="exit after this many seconds (default: run until signalled)")
    wd.set_defaults(handler=_watchdog)


def _stop_on_signals(stop: object) -> None:
    import asyncio
    import signal

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)  # type: ignore[attr-defined]


def _drive(args: argparse.Namespace) -> int:
    import asyncio
    import contextlib
    import json
    import sys

    from hw.lcm_adapter import LcmAdapter
    from hw.record import LcmRecorder
    from hw.robot import MBotInterface, RobotConfig
    from steinswarm.errors import CommandLineError

    if not args.rate > 0 or not args.duration >= 0:
        raise CommandLineError(f"--rate must be > 0 and --duration >= 0, got {args.rate} and {args.duration}")

    async def main() -> int:
        config = RobotConfig(
            kinematics=args.kinematics,
            pose_source=args.pose_source,
            max_linear=args.max_linear,
            max_angular=args.max_angular,
            stale_pose_s=None if args.no_pose else args.stale_pose,
            command_timeout_s=max(0.5, 3.0 / args.rate),
        )
        adapter = LcmAdapter(args.lcm)
        recorder = LcmRecorder(adapter, args.record, overwrite=True) if args.record else None
        stop = asyncio.Event()
        _stop_on_signals(stop)
        result: dict[str, object] = {"lcm": args.lcm}
        try:
            async with MBotInterface(adapter, config) as robot:
                start = None if args.no_pose else await robot.wait_for_pose(args.wait_pose)
                result["start"] = None if start is None else [start.x, start.y, start.theta]
                print(f"drive: driving for {args.duration} s", file=sys.stderr, flush=True)
                loop = asyncio.get_running_loop()
                end_at = loop.time() + args.duration
                sent = 0
                while loop.time() < end_at and not stop.is_set():
                    if args.frame == "world":
                        robot.drive_world(args.vx, args.vy, args.wz)
                    else:
                        robot.drive(args.vx, args.vy, args.wz)
                    sent += 1
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), timeout=min(1.0 / args.rate, end_at - loop.time()))
                robot.stop()
                result["commands"] = sent
                result["interrupted"] = stop.is_set()
                if not args.no_pose:
                    await asyncio.sleep(args.settle)
                    end = robot.pose()
                    result["end"] = None if end is None else [end.x, end.y, end.theta]
                    result["pose_age_s"] = robot.pose_age
                result["stop_reason"] = robot.stop_reason
        finally:
            if recorder is not None:
                recorder.close()
                result["recorded_events"] = recorder.events
            adapter.close()
        print(json.dumps(result), flush=True)
        return 0

    return asyncio.run(main())


def _watchdog(args: argparse.Namespace) -> int:
    import asyncio

    from hw.lcm_adapter import LcmAdapter
    from hw.watchdog import run_watchdog

    async def main() -> int:
        adapter = LcmAdapter(args.lcm)
        try:
            stop = asyncio.Event()
            _stop_on_signals(stop)
            if args.duration is not None:
                asyncio.get_running_loop().call_later(args.duration, stop.set)
            print(
                f"watchdog: listening on {args.heartbeat_channel} ({args.lcm}), timeout {args.timeout} s",
                flush=True,
            )
            core = await run_watchdog(
                adapter,
                timeout_s=args.timeout,
                heartbeat_channel=args.heartbeat_channel,
                command_channel=args.command_channel,
                stop=stop,
                on_trip=lambda n: print(f"watchdog: heartbeat lost, zeroed {args.command_channel} ({n})", flush=True),
            )
        finally:
            adapter.close()
        print(f"watchdog: exiting after {core.trips} trip(s)", flush=True)
        return 0

    return asyncio.run(main())
