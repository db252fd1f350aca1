"""`steinswarm bridge serve --lcm` with a `steinswarm sim` MBot, spoken to by roslibpy: run INSIDE a private netns.

Never run this on the host network: the sim and the bridge talk udpm multicast (test_bridge_roslibpy.py starts
it with `unshare -n`). Prints one JSON line: what the roslibpy client saw, and the processes' output.

    python tests/bridge_netns_serve.py
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from tests.netns_lcm_scenarios import finish, steinswarm

URL = "udpm://239.255.76.67:7667?ttl=0"
TOKEN = "k3y"
HERE = Path(__file__).resolve().parent


def wait_line(proc: subprocess.Popen[str], pattern: str, timeout: float) -> re.Match:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        match = re.search(pattern, line)
        if match:
            return match
    raise RuntimeError(f"no line matching {pattern!r} from {proc.args}: {''.join(seen)[-2000:]}")


def main() -> None:
    sim = steinswarm("sim", "--lcm", URL, "--id", "5", "--start", "0.0", "0.0", "0.0")
    serve = None
    try:
        wait_line(sim, r"^sim:", 30)
        serve = steinswarm("bridge", "serve", "--lcm", URL, "--port", "0", "--token", TOKEN, "--public-read")
        port = int(wait_line(serve, r"bridge listening on ws://127\.0\.0\.1:(\d+)", 30)[1])
        checks = subprocess.run(
            [sys.executable, str(HERE / "bridge_roslibpy_checks.py"), "lcm", str(port), TOKEN],
            capture_output=True,
            text=True,
            timeout=120,
            env=dict(os.environ),
        )
        lines = checks.stdout.strip().splitlines()
        result = json.loads(lines[-1]) if checks.returncode == 0 and lines else None
        out = {"rc": checks.returncode, "roslibpy": result, "stderr": checks.stderr[-3000:]}
    finally:
        out_serve = finish(serve, 20) if serve is not None else ""
        out_sim = finish(sim, 20)
    out.update(serve=out_serve[-3000:], sim=out_sim[-1000:])
    print(json.dumps(out))


if __name__ == "__main__":
    main()
