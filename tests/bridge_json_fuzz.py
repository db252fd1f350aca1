"""The JSON fuzzing client of test_bridge_json.py, run as a process: seeded random text frames at a bridge.

    python tests/bridge_json_fuzz.py URL FRAMES SEED [RATE]   # RATE: frames per second at most (1000)

Sends FRAMES fuzzed text frames (bad JSON, non-objects, NaN/Infinity/1e999/huge integers, deep nesting, lone
surrogates, unknown ops, wrong types; never `auth`, which would close the connection), then a valid
`call_service` of `/status` with id "final", reads every reply (each must be valid JSON) and prints one JSON line
of counts. Loopback only; bounded in count, and paced to RATE frames per second.
"""

from __future__ import annotations

import json
import random
import sys
import threading
import time

from websockets.sync.client import connect as sync_connect

OPS = ["subscribe", "unsubscribe", "publish", "call_service", "advertise", "unadvertise", "set_level", "nope"]
KEYS = ["id", "topic", "service", "msg", "args", "type", "throttle_rate", "queue_length", "compression", "level"]
NAMES = ["/belief", "belief", "status", "/goal", "plan", "/rosapi/topics", "/rosapi/topic_type", "nope"]
ODD = ["NaN", "-Infinity", "1e999", "123456789012345678901234567890", "-0", "1e-400", "true", "null", '"\\ud800"']


def json_text(rng: random.Random, depth: int = 0) -> str:
    """A random JSON value as text, with tokens the json module never writes (NaN, 1e999, huge ints)."""
    kind = rng.random()
    if depth > 3 or kind < 0.35:
        return rng.choice([*ODD, str(rng.randint(-(2**70), 2**70)), repr(rng.uniform(-1e9, 1e9)), '"x"', '""'])
    if kind < 0.5:
        return json.dumps("".join(rng.choice('ab/\\"é\u2603 ') for _ in range(rng.randrange(8))))
    if kind < 0.75:
        return "[" + ",".join(json_text(rng, depth + 1) for _ in range(rng.randrange(4))) + "]"
    items = (f"{json.dumps(rng.choice([*KEYS, 'x', 'vx']))}:{json_text(rng, depth + 1)}" for _ in range(3))
    return "{" + ",".join(items) + "}"


def fuzz_frame(rng: random.Random) -> str:
    """One text frame: garbage, a non-object, deep nesting, or a plausible op (never auth) with random fields."""
    kind = rng.random()
    if kind < 0.1:
        return "".join(rng.choice('{}[]":,0aeE-+. \\') for _ in range(rng.randrange(1, 40)))
    if kind < 0.2:
        return json_text(rng)
    if kind < 0.25:
        n = rng.randrange(30, 3000)
        return '{"op":"publish","topic":"/belief","msg":' + "[" * n + "]" * n + "}"
    fields = [f'"op":{json.dumps(rng.choice(OPS))}']
    for key in KEYS:
        if rng.random() < 0.4:
            fields.append(f"{json.dumps(key)}:{json_text(rng)}")
    if rng.random() < 0.7:
        fields.append(f'"{rng.choice(["topic", "service"])}":{json.dumps(rng.choice(NAMES))}')
    text = "{" + ",".join(fields) + "}"
    if rng.random() < 0.15:  # truncate or corrupt one character
        cut = rng.randrange(len(text))
        text = text[:cut] if rng.random() < 0.5 else text[:cut] + rng.choice('{"]\\') + text[cut + 1 :]
    return text


def fuzz_connection(url: str, frames: int, seed: int, rate: float = 1000.0) -> dict:
    """Send `frames` fuzzed text frames from a thread of its own, then a valid call; count what came back."""
    rng = random.Random(seed)
    counts: dict = {"status_errors": 0, "frames": 0, "final": None, "non_json": 0}
    with sync_connect(url, compression=None, max_size=1 << 22) as ws:
        done = threading.Event()

        def reader() -> None:
            for data in ws:
                counts["frames"] += 1
                try:
                    frame = json.loads(data)  # every reply is valid JSON (the standard module, strict)
                except (TypeError, ValueError):
                    counts["non_json"] += 1
                    continue
                if frame.get("op") == "status" and frame.get("level") == "error":
                    counts["status_errors"] += 1
                if frame.get("id") == "final" and frame.get("op") == "service_response":
                    counts["final"] = frame
                    done.set()
                    return

        thread = threading.Thread(target=reader)
        thread.start()
        started = time.monotonic()
        for i in range(frames):
            ws.send(fuzz_frame(rng))
            if i % 50 == 49:  # paced: at most `rate` frames per second
                time.sleep(max(0.0, started + (i + 1) / rate - time.monotonic()))
        ws.send(json.dumps({"op": "call_service", "service": "/status", "id": "final"}))
        done.wait(90)
        thread.join(5)
    return counts


def main() -> None:
    url, frames, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    rate = float(sys.argv[4]) if len(sys.argv) > 4 else 1000.0
    started = time.perf_counter()
    counts = fuzz_connection(url, frames, seed, rate)
    counts["seconds"] = time.perf_counter() - started
    print(json.dumps(counts), flush=True)


if __name__ == "__main__":
    main()
