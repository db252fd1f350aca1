"""A real roslibpy client against a steinswarm bridge; run as a process (twisted's reactor runs once per process).

    python tests/bridge_roslibpy_checks.py agent PORT TOKEN   # a live agent: belief topic, status and goal services
    python tests/bridge_roslibpy_checks.py lcm PORT TOKEN     # `bridge serve --lcm`: pose topics, MBOT_VEL_CMD

Connects to 127.0.0.1:PORT, makes the calls a generic rosbridge client makes, and prints one JSON line of what it
saw for the test to assert on. Nothing is asserted here, so a failure shows what arrived.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import roslibpy


def wait_messages(ros: roslibpy.Ros, name: str, type_: str, count: int, timeout: float) -> list:
    got: list = []
    done = threading.Event()

    def on_msg(msg):
        got.append(msg)
        if len(got) >= count:
            done.set()

    topic = roslibpy.Topic(ros, name, type_, queue_length=1)
    topic.subscribe(on_msg)
    done.wait(timeout)
    topic.unsubscribe()
    return got[:count]  # more may have come in before the unsubscribe took effect


def call(ros: roslibpy.Ros, name: str, args: dict | None = None) -> dict:
    """{"values": ...} or {"error": ...}: roslibpy raises ServiceException on `result: false`."""
    try:
        values = roslibpy.Service(ros, name, "steinswarm/Any").call(roslibpy.ServiceRequest(args or {}), timeout=30)
        return {"values": dict(values)}
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def main() -> None:
    mode, port, token = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    ros = roslibpy.Ros(host="127.0.0.1", port=port)
    ros.run(timeout=20)
    out: dict = {"connected": ros.is_connected}
    out["topics"] = ros.get_topics()
    out["services"] = ros.get_services()
    out["types"] = call(ros, "/rosapi/topics")["values"]["types"]
    stamp = ros.get_time()
    out["time"] = [stamp.secs, stamp.nsecs]
    out["nodes"] = ros.get_nodes()
    if mode == "agent":
        out["belief_type"] = ros.get_topic_type("/belief")
        out["status"] = call(ros, "/status")
        out["goal_without_token"] = call(ros, "/goal", {"x": 0.5, "y": 0.0})
        ros.send_on_ready(roslibpy.Message({"op": "auth", "token": token}))
        out["goal_with_token"] = call(ros, "/goal", {"x": 0.5, "y": 0.0})
        beliefs = wait_messages(ros, "/belief", "steinswarm/BeliefSummary", 3, timeout=30)
        out["beliefs"] = [
            {"robot_id": b["robot_id"], "seq": b["seq"], "positions": b["positions"], "log_unary": b["log_unary"]}
            for b in beliefs
        ]
        out["status_after"] = call(ros, "/status")
    else:
        out["pose_type"] = ros.get_topic_type("/MBOT_ODOMETRY")
        out["poses"] = wait_messages(ros, "/MBOT_ODOMETRY", "mbot_lcm_msgs/pose2D_t", 3, timeout=20)
        cmd = roslibpy.Topic(ros, "/MBOT_VEL_CMD", "mbot_lcm_msgs/twist2D_t")
        cmd.publish(roslibpy.Message({"vx": 0.2, "vy": 0.0, "wz": 0.0}))  # no token yet: refused
        time.sleep(0.5)
        out["pose_before_auth"] = wait_messages(ros, "/MBOT_ODOMETRY", "mbot_lcm_msgs/pose2D_t", 1, timeout=10)
        ros.send_on_ready(roslibpy.Message({"op": "auth", "token": token}))
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:  # re-sent like teleop does, the bridge's deadman stops it after
            cmd.publish(roslibpy.Message({"vx": 0.2, "vy": 0.0, "wz": 0.0}))
            time.sleep(0.1)
        out["pose_after_drive"] = wait_messages(ros, "/MBOT_ODOMETRY", "mbot_lcm_msgs/pose2D_t", 1, timeout=10)
        out["status"] = call(ros, "/info")
    ros.terminate()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
