"""Agent config: TOML parsing, defaults, round trip, and errors that name the key."""

from __future__ import annotations

import pytest

from agent.config import DEFAULT_LCM_URL, config_from_dict, config_to_toml, load_config
from agent.errors import ConfigError

GOOD = """
robot_id = 2
goal = [1.0, -0.5]
token = "s3cret"
[bridge]
host = "0.0.0.0"
port = 9091
[[neighbours]]
id = 1
url = "ws://10.0.0.11:9090"
[limits]
max_speed = 0.4
[planner]
particles = 40
iterations = 2
[comm]
stale_policy = "predict"
max_summary_age = 0.8
[[obstacles]]
shape = "circle"
center = [0.0, 0.0]
radius = 0.3
"""


def test_load_good_config_and_round_trip(tmp_path):
    """A full config loads with its values and defaults, and config_to_toml writes it back identically."""
    p = tmp_path / "a.toml"
    p.write_text(GOOD)
    cfg = load_config(p)
    assert cfg.robot_id == 2 and cfg.goal == (1.0, -0.5) and cfg.lcm_url == DEFAULT_LCM_URL
    assert cfg.bridge_port == 9091 and cfg.neighbours[0].url == "ws://10.0.0.11:9090"
    assert cfg.planner.particles == 40 and cfg.planner.horizon == 10 and cfg.planner.dt == 0.25
    assert cfg.comm.stale_policy == "predict" and cfg.obstacles[0].radius == 0.3
    q = tmp_path / "b.toml"
    q.write_text(config_to_toml(cfg))
    assert load_config(q) == cfg


@pytest.mark.parametrize(
    ("raw", "text"),
    [
        ({}, "robot_id is missing"),
        ({"robot_id": "a"}, "robot_id must be an integer, got str"),
        ({"robot_id": 1, "colour": 3}, "unknown key colour"),
        ({"robot_id": 1, "planner": {"particles": 1}}, "planner.particles must be in [2, 10000], got 1"),
        ({"robot_id": 1, "planner": {"speed": 1}}, "unknown key planner.speed"),
        ({"robot_id": 1, "comm": {"stale_policy": "guess"}}, "comm.stale_policy must be one of absent, predict"),
        ({"robot_id": 1, "goal": [1.0]}, "goal must be a list of two numbers"),
        ({"robot_id": 1, "goal": [1.0, float("nan")]}, "goal[1] must be a finite number"),
        ({"robot_id": 1, "bridge": {"port": 70000}}, "bridge.port must be in [0, 65535]"),
        ({"robot_id": 1, "neighbours": [{"id": 1, "url": "x"}]}, "neighbours[0].id is 1, this robot's own id"),
        ({"robot_id": 1, "neighbours": [{"id": 2}]}, "neighbours[0].url is missing"),
        ({"robot_id": 1, "limits": {"max_speed": -1}}, "limits.max_speed must be > 0"),
        ({"robot_id": 1, "obstacles": [{"shape": "box", "center": [0, 0]}]}, "obstacles[0].shape must be one of"),
        ({"robot_id": 1, "token_env": "NOPE_NOT_SET"}, "token_env names $NOPE_NOT_SET"),
    ],
)
def test_bad_config_names_the_key(raw, text):
    """Each bad value raises ConfigError naming the key and what was expected."""
    with pytest.raises(ConfigError) as err:
        config_from_dict(raw, env={})
    assert text in str(err.value)


def test_bad_file_names_the_file(tmp_path):
    """Unreadable and non-TOML files give an error with the path."""
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")
    p = tmp_path / "bad.toml"
    p.write_text("robot_id = = 3")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_config(p)
