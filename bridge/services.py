"""The services every bridge server offers: `list`, `info`, `time`, and the rosapi ones generic clients call.

rosapi names and fields follow what roslibpy and roslibjs read: `/rosapi/topics` (`topics`, `types`),
`/rosapi/services` (`services`), `/rosapi/topic_type` (`type`), `/rosapi/service_type` (`type`),
`/rosapi/get_time` (`time.secs`, `time.nsecs`) and `/rosapi/nodes` (one node: this robot). Names are listed
with their leading `/`; types are our schema names (`steinswarm/BeliefSummary`, `mbot_lcm_msgs/twist2D_t`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from bridge import protocol as p
from bridge.errors import ServiceError
from steinswarm import PROTOCOL_VERSION, __version__

if TYPE_CHECKING:
    from bridge.server import BridgeServer


def register(server: BridgeServer) -> None:
    """Add the built-in services to a fresh server."""
    endpoint = server.endpoint

    def list_(args: dict) -> dict[str, Any]:
        topics = [
            {"name": t.name, "type": t.type, "writable": t.writable, "description": t.description}
            | ({"schema": t.schema.describe()} if t.schema else {})
            for t in endpoint.topics.values()
        ]
        services = [
            {"name": s.name, "type": s.type, "commanding": s.commanding, "description": s.description}
            | ({"args": s.args.describe()} if s.args else {})
            for s in endpoint.services.values()
        ]
        return {"topics": topics, "services": services}

    def info(args: dict) -> dict[str, Any]:
        return {
            "robot_id": None,
            **server.info,
            "software_version": __version__,
            "protocol_version": PROTOCOL_VERSION,
            "encodings": ["msgpack (binary frames)", "rosbridge v2 JSON (text frames)"],
            "auth_required": server.token is not None,
            "public_read": server.public_read,
            "max_size": server.max_size,
        }

    def time_(args: dict) -> dict[str, Any]:
        return {"utime": round(server.clock() * 1e6)}

    def topics(args: dict) -> dict[str, Any]:
        return {
            "topics": ["/" + name for name in endpoint.topics],
            "types": [t.type for t in endpoint.topics.values()],
        }

    def services(args: dict) -> dict[str, Any]:
        return {"services": ["/" + name for name in endpoint.services]}

    def topic_type(args: dict) -> dict[str, Any]:
        topic = endpoint.topic(args["topic"])
        if topic is None:
            raise ServiceError(f"unknown topic {args['topic']!r}")
        return {"type": topic.type}

    def service_type(args: dict) -> dict[str, Any]:
        service = endpoint.service(args["service"])
        if service is None:
            raise ServiceError(f"unknown service {args['service']!r}")
        return {"type": service.type}

    def get_time(args: dict) -> dict[str, Any]:
        secs, nsecs = divmod(round(server.clock() * 1e9), 1_000_000_000)
        return {"time": {"secs": secs, "nsecs": nsecs}}

    def nodes(args: dict) -> dict[str, Any]:
        robot = server.info.get("robot_id")
        return {"nodes": ["/steinswarm_bridge" if robot is None else f"/steinswarm_robot_{robot}"]}

    add = server.add_service
    add("list", list_, description="topics and services with their types", type="steinswarm/List")
    add("info", info, description="robot id, hostname, software and protocol version", type="steinswarm/Info")
    add("time", time_, description="server clock in microseconds since the Unix epoch", type="steinswarm/Time")
    add("rosapi/topics", topics, description="topic names and types (rosapi)", type="rosapi/Topics")
    add("rosapi/services", services, description="service names (rosapi)", type="rosapi/Services")
    add(
        "rosapi/topic_type",
        topic_type,
        args=p.Schema({"topic": str}),
        description="the type of a topic (rosapi)",
        type="rosapi/TopicType",
    )
    add(
        "rosapi/service_type",
        service_type,
        args=p.Schema({"service": str}),
        description="the type of a service (rosapi)",
        type="rosapi/ServiceType",
    )
    add("rosapi/get_time", get_time, description="server clock as secs and nsecs (rosapi)", type="rosapi/GetTime")
    add("rosapi/nodes", nodes, description="the one node: this robot (rosapi)", type="rosapi/Nodes")
