"""`steinswarm bridge ...`: query, command or serve the websocket bridge (the ros2 / lcm-spy habit).

Registration only uses argparse; websockets, numpy and lcm are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

DEFAULT_URL_HELP = "robot address: ws://HOST:PORT, HOST:PORT or HOST (port 9090)"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bridge",
        help="query, command or serve the websocket bridge",
        description=(
            "Talk to a robot's bridge (rosbridge v2 ops over websockets: msgpack on binary frames, which this "
            "tool speaks, and rosbridge JSON on text frames for roslibpy/roslibjs): list its topics and "
            "services, print its info, echo a topic or measure its rate, call a service, publish a message. "
            "`serve` runs a standalone bridge that exposes an MBot's LCM channels as topics. "
            "The token comes from --token or $STEINSWARM_TOKEN."
        ),
    )
    sub = parser.add_subparsers(dest="bridge_command", metavar="ACTION", required=True)

    def client_parser(name: str, help: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help, description=help)
        sp.add_argument("url", metavar="URL", help=DEFAULT_URL_HELP)
        sp.add_argument("--token", default=os.environ.get("STEINSWARM_TOKEN"), help="auth token")
        sp.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply (default 5)")
        return sp

    sp = client_parser("list", "list the topics and services a bridge offers, with their types")
    sp.set_defaults(handler=_run(_list))
    sp = client_parser("info", "print robot id, hostname, software and protocol version, clock offset")
    sp.set_defaults(handler=_run(_info))
    sp = client_parser("echo", "print the messages of a topic (arrays summarized by shape and stats)")
    sp.add_argument("topic", metavar="TOPIC")
    sp.add_argument("--once", action="store_true", help="print one message and exit")
    sp.add_argument("--throttle", type=float, default=0.0, metavar="MS", help="at most one message per MS ms")
    sp.add_argument("--full", action="store_true", help="print arrays in full instead of a summary")
    sp.set_defaults(handler=_run(_echo))
    sp = client_parser("hz", "measure the rate at which a topic arrives")
    sp.add_argument("topic", metavar="TOPIC")
    sp.add_argument("--window", type=float, default=1.0, help="seconds between two reports (default 1)")
    sp.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    sp.set_defaults(handler=_run(_hz))
    sp = client_parser("call", "call a service and print its response")
    sp.add_argument("service", metavar="SERVICE")
    sp.add_argument("args", metavar="ARGS_JSON", nargs="?", default="{}", help="arguments, e.g. '{\"x\": 1.0}'")
    sp.add_argument("--json", action="store_true", help="print the response as JSON (arrays as lists)")
    sp.set_defaults(handler=_run(_call))
    sp = client_parser("pub", "publish one message (or --rate HZ repeatedly) to a writable topic")
    sp.add_argument("topic", metavar="TOPIC")
    sp.add_argument("msg", metavar="MSG_JSON", help='the message, e.g. \'{"vx": 0.2, "vy": 0, "wz": 0}\'')
    sp.add_argument("--rate", type=float, default=None, metavar="HZ", help="repeat at this rate until Ctrl-C")
    sp.add_argument("--count", type=int, default=None, help="with --rate: stop after this many")
    sp.set_defaults(handler=_run(_pub))

    sp = sub.add_parser(
        "discover",
        help="list the robots announcing themselves on this network (mDNS, _steinswarm._tcp)",
        description=(
            "Browse the local network for robots whose agent runs with comm.discover = true and print each one's "
            "id, bridge URL, protocol version and whether commanding needs the token. A robot that speaks another "
            "protocol version is listed and marked as not usable. Discovery never replaces the token."
        ),
    )
    sp.add_argument("--timeout", type=float, default=3.0, help="seconds to listen for answers (default 3)")
    sp.add_argument("--json", action="store_true", help="print the robots as JSON")
    sp.set_defaults(handler=_run(_discover))

    sp = sub.add_parser(
        "serve",
        help="run a standalone bridge (optionally exposing an MBot's LCM channels as topics)",
        description=(
            "Serve the bridge API. With --lcm, every MBot LCM channel becomes a topic of its mbot_lcm_msgs "
            "type; MBOT_VEL_CMD and MBOT_ODOMETRY_RESET are writable and need the token when one is set, "
            "velocity commands are range-checked and a zero twist follows when commands stop."
        ),
    )
    sp.add_argument("--host", default="127.0.0.1", help="interface to bind (0.0.0.0 serves every interface)")
    sp.add_argument("--port", type=int, default=9090, help="port (0 picks a free one; default 9090)")
    sp.add_argument(
        "--lcm", metavar="URL", default=None, help="expose this LCM bus, e.g. udpm://239.255.76.67:7667?ttl=0"
    )
    sp.add_argument("--token", default=os.environ.get("STEINSWARM_TOKEN"), help="require this token to command")
    sp.add_argument("--public-read", action="store_true", help="allow read-only ops without the token")
    sp.add_argument("--max-size", type=int, default=1 << 20, metavar="BYTES", help="largest frame (default 1 MiB)")
    sp.add_argument("--robot-id", type=int, default=None, help="robot id reported by the info service")
    sp.add_argument("--cmd-timeout", type=float, default=0.5, help="seconds before a zero twist (default 0.5)")
    sp.set_defaults(handler=_run(_serve))


def _run(coro_fn):
    """Run an async handler. Bridge errors (refused, timed out, connection lost) and bad JSON arguments propagate as
    `SteinswarmError`s, which `steinswarm`'s main prints as one line and exits 2 on."""

    def handler(args: argparse.Namespace) -> int:
        import asyncio

        from steinswarm.errors import CommandLineError

        try:
            return asyncio.run(coro_fn(args))
        except json.JSONDecodeError as exc:
            raise CommandLineError(f"invalid JSON: {exc}") from exc

    return handler


def _client(args: argparse.Namespace):
    from bridge.client import BridgeClient

    return BridgeClient(args.url, token=args.token, request_timeout=args.timeout, reconnect=False)


def format_value(value: Any, indent: int = 0, full: bool = False) -> str:
    """Readable text for a decoded message: maps as indented keys, arrays as dtype, shape and stats."""
    import numpy as np

    pad = "  " * indent
    if isinstance(value, dict):
        if not value:
            return "{}"
        lines = []
        for k, v in value.items():
            text = format_value(v, indent + 1, full)
            nested = isinstance(v, dict | list) and "\n" in text
            lines.append(f"{pad}{k}:" + (f"\n{text}" if nested else f" {text.strip()}"))
        return "\n".join(lines)
    if isinstance(value, list):
        if all(not isinstance(v, dict | list) for v in value):
            return json.dumps(value, default=str)
        return "\n".join(f"{pad}- {format_value(v, indent + 1, full).strip()}" for v in value)
    if isinstance(value, np.ndarray):
        if full or value.size <= 8:
            return f"array {value.dtype} {list(value.shape)} {np.array2string(value, separator=', ')}"
        if value.dtype.kind in "biuf" and value.size:
            data = value.astype(np.float64)
            return (
                f"array {value.dtype} {list(value.shape)} min {data.min():.4g} max {data.max():.4g} "
                f"mean {data.mean():.4g}"
            )
        return f"array {value.dtype} {list(value.shape)}"
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    return str(value)


def _to_json(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _to_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_json(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return value


async def _list(args: argparse.Namespace) -> int:
    async with _client(args) as client:
        listing = await client.call("list")
    print("topics:")
    for t in listing["topics"]:
        mode = "rw" if t["writable"] else "r "
        print(f"  {mode} {t['name']}  [{t['type']}]" + (f"  {t['description']}" if t.get("description") else ""))
    print("services:")
    for s in listing["services"]:
        mark = "commanding" if s["commanding"] else "read-only"
        args_text = f"  args {json.dumps(s['args'])}" if s.get("args") else ""
        kind = f"  [{s['type']}]" if s.get("type") else ""  # servers before the JSON codec sent no type
        line = f"  {s['name']}  ({mark}){kind}{args_text}"
        print(line + (f"  {s['description']}" if s.get("description") else ""))
    return 0


async def _info(args: argparse.Namespace) -> int:
    import time

    async with _client(args) as client:
        info = await client.call("info")
        listing = await client.call("list")
        t0 = time.time_ns() // 1000
        clock = await client.call("time")
        t1 = time.time_ns() // 1000
    print(format_value(info))
    print("topic types: " + ", ".join(f"{t['name']} [{t['type']}]" for t in listing["topics"]))
    offset = clock["utime"] - (t0 + t1) / 2
    print(f"clock offset: {offset / 1000:+.3f} ms (round trip {(t1 - t0) / 1000:.3f} ms)")
    return 0


async def _echo(args: argparse.Namespace) -> int:
    async with _client(args) as client:
        sub = await client.subscribe(args.topic, throttle_rate=args.throttle, queue_length=10)
        async for msg in sub:
            print(format_value(msg, full=args.full))
            print("---", flush=True)
            if args.once:
                break
    return 0


async def _hz(args: argparse.Namespace) -> int:
    import asyncio
    import itertools
    import time

    from bridge.client import RequestTimeout

    async with _client(args) as client:
        sub = await client.subscribe(args.topic, queue_length=100)
        start = last = time.monotonic()
        stamps: list[float] = []
        count = 0
        while args.duration is None or time.monotonic() - start < args.duration:
            try:
                await sub.get(timeout=args.window)
                stamps.append(time.monotonic())
            except RequestTimeout:
                pass
            now = time.monotonic()
            if now - last >= args.window:
                window = [t for t in stamps if t > last]
                count += len(window)
                if len(window) >= 2:
                    gaps = [b - a for a, b in itertools.pairwise(window)]
                    rate = (len(window) - 1) / (window[-1] - window[0])
                    lo, hi = min(gaps) * 1000, max(gaps) * 1000
                    print(f"average rate: {rate:.2f} Hz  min {lo:.1f} ms  max {hi:.1f} ms")
                else:
                    print(f"average rate: {len(window)} message(s) in {now - last:.1f} s", flush=True)
                sys.stdout.flush()
                stamps, last = [], now
            await asyncio.sleep(0)
    print(f"{count} messages in {time.monotonic() - start:.1f} s")
    return 0


async def _call(args: argparse.Namespace) -> int:
    call_args = json.loads(args.args)
    if not isinstance(call_args, dict):
        from steinswarm.errors import CommandLineError

        raise CommandLineError(f"ARGS_JSON must be a JSON object, got {type(call_args).__name__}")
    async with _client(args) as client:
        values = await client.call(args.service, call_args)
    print(json.dumps(_to_json(values), indent=2) if args.json else format_value(values))
    return 0


async def _pub(args: argparse.Namespace) -> int:
    import asyncio

    msg = json.loads(args.msg)
    async with _client(args) as client:
        if args.rate is None:
            note = await client.publish(args.topic, msg)
            print(f"published to {args.topic}" + (f" ({note})" if note else ""))
            return 0
        sent = 0
        while args.count is None or sent < args.count:
            await client.publish(args.topic, msg)
            sent += 1
            await asyncio.sleep(1.0 / args.rate)
        print(f"published {sent} messages to {args.topic}")
    return 0


async def _discover(args: argparse.Namespace) -> int:
    from bridge.discovery import discover
    from steinswarm.errors import CommandLineError

    if not args.timeout > 0:
        raise CommandLineError(f"--timeout must be > 0, got {args.timeout}")
    robots, errors = await discover(args.timeout)
    if args.json:
        rows = [
            {"id": r.id, "url": r.url, "version": r.version, "auth": r.auth, "usable": r.compatible, "name": r.name}
            for r in robots
        ]
        print(json.dumps(rows, indent=2))
        return 0
    if not robots:
        print(f"no robots answered within {args.timeout:g} s")
    for r in robots:
        note = "" if r.compatible else f"  NOT USABLE: {r.why_not}"
        print(f"robot {r.id}  {r.url}  protocol {r.version}  {'token needed' if r.auth else 'no token'}{note}")
    for name, why in errors.items():
        print(f"skipped {name}: {why}", file=sys.stderr)
    return 0


async def _serve(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import signal

    from bridge.server import BridgeServer

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("bridge.server.websockets").setLevel(logging.WARNING)
    info = {} if args.robot_id is None else {"robot_id": args.robot_id}
    server = BridgeServer(
        args.host,
        args.port,
        token=args.token,
        public_read=args.public_read,
        max_size=args.max_size,
        info=info,
    )
    topics = None
    if args.lcm is not None:
        from bridge.lcm_topics import LcmTopics
        from hw.lcm_support import import_lcm

        lcm = import_lcm()

        topics = LcmTopics(server, lcm.LCM(args.lcm), cmd_timeout=args.cmd_timeout)
        topics.attach()
    await server.start()
    print(f"bridge listening on {server.url}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    if topics is not None:
        topics.close()
    await server.stop()
    print("bridge stopped", flush=True)
    return 0
