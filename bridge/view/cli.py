"""`steinswarm view`: serve the live dashboard of robots (by URL or fleet file) or the replay of a finished run.

Registration is argparse only; the handler imports websockets and starts the view server.
"""

from __future__ import annotations

import argparse
import os
import tomllib
from pathlib import Path

from steinswarm.errors import CommandLineError


def load_fleet(path: str | Path) -> list[tuple[int, str]]:
    """`(id, url)` per `[[robot]]` of a fleet file (TOML: `id` an integer, `url` a bridge URL); the whole fleet
    parser of the view, in one place so that a richer fleet-file module can replace it."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise CommandLineError(f"--fleet: cannot read {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CommandLineError(f"--fleet: {path} is not valid TOML: {exc}") from None
    robots = doc.get("robot")
    if not isinstance(robots, list) or not robots:
        raise CommandLineError(f'--fleet: {path} has no [[robot]] entries (each with id = N and url = "ws://...")')
    out = []
    for i, r in enumerate(robots):
        rid, url = r.get("id"), r.get("url")
        if isinstance(rid, bool) or not isinstance(rid, int) or rid < 0:
            raise CommandLineError(f"--fleet: robot[{i}].id must be a non-negative integer, got {rid!r}")
        if not isinstance(url, str) or not url:
            raise CommandLineError(f'--fleet: robot[{i}].url must be a bridge URL like "ws://robot1.local:9090"')
        if any(rid == o for o, _ in out):
            raise CommandLineError(f"--fleet: robot id {rid} appears twice in {path}")
        out.append((rid, url))
    return out


def _bounds(text: str) -> tuple[float, float, float, float]:
    try:
        parts = tuple(float(v) for v in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"expected XMIN,XMAX,YMIN,YMAX in metres, got {text!r}")
    return parts  # type: ignore[return-value]


def register(subparsers: argparse._SubParsersAction) -> None:
    vw = subparsers.add_parser(
        "view",
        help="live dashboard in the browser: watch and command running robots, or replay a finished run",
        description=(
            "Start the view server and print the page's URL. It connects to each robot's bridge (URLs on the "
            "command line or a fleet file), holds one subscription per robot however many pages are open, and "
            "serves the page (map with robots, goals, plans, belief particles and links; a panel per robot; "
            "goal by click, stop and resume) on one port over HTTP and websocket. With --replay it plays a "
            "`steinswarm swarm` output folder instead. Ctrl-C ends it. See docs/view.md."
        ),
    )
    vw.add_argument("urls", nargs="*", metavar="URL", help="robot bridge URLs (ws://host:port, host:port or host)")
    vw.add_argument("--fleet", metavar="FILE", help="fleet file (TOML): [[robot]] entries with id and url")
    vw.add_argument(
        "--discover",
        type=float,
        nargs="?",
        const=3.0,
        metavar="SECONDS",
        help="find the robots on the LAN over mDNS (agents with comm.discover = true), browsing SECONDS (default 3) "
        "before serving; robots of another bridge protocol are listed and left out; commands still need the token",
    )
    vw.add_argument("--replay", metavar="DIR", help="replay a finished `steinswarm swarm` run from its --out folder")
    vw.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1)")
    vw.add_argument("--port", type=int, default=8080, help="port of the page and its websocket (default 8080, 0 = any)")
    vw.add_argument(
        "--token-env",
        default="STEINSWARM_TOKEN",
        metavar="NAME",
        help="environment variable holding the robots' token (default STEINSWARM_TOKEN); when set, pages must "
        "enter it before commanding",
    )
    vw.add_argument(
        "--bounds",
        type=_bounds,
        metavar="XMIN,XMAX,YMIN,YMAX",
        help="arena in metres: drawn, and goals outside refused",
    )
    vw.set_defaults(handler=_view)


def _view(args: argparse.Namespace) -> int:
    import asyncio

    sources = sum(bool(s) for s in (args.urls, args.fleet, args.replay, args.discover is not None))
    if sources != 1:
        raise CommandLineError("give robot URLs, --fleet FILE, --discover or --replay DIR (exactly one of them)")
    if not 0 <= args.port <= 65535:
        raise CommandLineError(f"--port must be 0 to 65535, got {args.port}")
    token = os.environ.get(args.token_env) or None
    replay = None
    robots: list[tuple[int | None, str]] = []
    if args.replay:
        from bridge.view.replay import Replay

        replay = Replay.load(args.replay)
    elif args.fleet:
        robots = list(load_fleet(args.fleet))
    elif args.discover is not None:
        robots = asyncio.run(_discovered(args.discover))
    else:
        robots = [(None, url) for url in args.urls]
    return asyncio.run(_serve(robots, args, token, replay))


async def _discovered(seconds: float) -> list[tuple[int | None, str]]:
    """`(id, url)` of the usable robots that answered over mDNS within `seconds`; the others are named on stderr."""
    import sys

    from bridge.discovery import discover

    if not seconds > 0:
        raise CommandLineError(f"--discover must be a number of seconds > 0, got {seconds:g}")
    found, errors = await discover(seconds)
    for r in found:
        if not r.compatible:
            print(f"view: robot {r.id} at {r.url} listed but not used: {r.why_not}", file=sys.stderr)
    for name, why in errors.items():
        print(f"view: skipped {name}: {why}", file=sys.stderr)
    robots: list[tuple[int | None, str]] = [(r.id, r.url) for r in found if r.compatible]
    if not robots:
        raise CommandLineError(
            f"--discover: no usable robot answered within {seconds:g} s (agents announce themselves with "
            "comm.discover = true; mDNS must reach this host)"
        )
    return robots


async def _serve(robots, args, token, replay) -> int:  # type: ignore[no-untyped-def]
    import asyncio

    from bridge.view.server import ViewServer

    view = ViewServer(
        robots, host=args.host, port=args.port, robot_token=token, token=token, bounds=args.bounds, replay=replay
    )
    try:
        await view.start()
    except OSError as exc:
        raise CommandLineError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None
    what = f"replay of {args.replay}" if replay is not None else f"{len(robots)} robot(s)"
    print(f"view: {view.url} ({what}; Ctrl-C ends)", flush=True)
    try:
        await asyncio.Event().wait()  # until Ctrl-C
    finally:
        await view.stop()
    return 0
