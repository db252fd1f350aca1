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
        ({"robot_id": 1, "comm": {"stale_policy": "guess"}}, "comm.stale_policy must be one of hold, absent, predict"),
        ({"robot_id": 1, "comm": {"batch_reads": 1}}, "comm.batch_reads must be true or false"),
        ({"robot_id": 1, "comm": {"coalesce_timers": "yes"}}, "comm.coalesce_timers must be true or false"),
        ({"robot_id": 1, "planner": {"shed_after": 2.0}}, "planner.shed_after must be <= 1.0, got 2.0"),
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


def test_dataclasses_check_their_fields():
    """A config built in Python passes the same checks as TOML: bad values raise ConfigError naming the key."""
    from dataclasses import replace

    from agent.config import AgentConfig, CommSettings, Neighbour, ObstacleSpec, PlannerSettings

    with pytest.raises(ConfigError, match=r"particles must be in \[2, 10000\], got 1"):
        PlannerSettings(particles=1)
    with pytest.raises(ConfigError, match=r"inject_drop must be <= 1\.0, got 1\.5"):
        replace(CommSettings(), inject_drop=1.5)
    with pytest.raises(ConfigError, match="stale_policy must be one of hold, absent, predict"):
        CommSettings(stale_policy="guess")
    with pytest.raises(ConfigError, match=r"bridge.port must be in \[0, 65535\]"):
        AgentConfig(robot_id=0, bridge_port=70000)
    with pytest.raises(ConfigError, match=r"neighbours\[0\]\.id is 0, this robot.s own id"):
        AgentConfig(robot_id=0, neighbours=(Neighbour(0, "ws://x"),))
    with pytest.raises(ConfigError, match="radius must be > 0"):
        ObstacleSpec("circle", (0.0, 0.0))
    with pytest.raises(ConfigError, match="planner must be a PlannerSettings"):
        AgentConfig(robot_id=0, planner={"particles": 10})
    assert PlannerSettings(dt=1).dt == 1.0 and isinstance(PlannerSettings(dt=1).dt, float)


def test_toml_dump_walks_every_field():
    """config_to_toml writes every non-default field of every section and array, and reads back equal."""
    from dataclasses import fields

    from agent.config import (
        AgentConfig,
        CommSettings,
        Neighbour,
        ObstacleSpec,
        PlannerSettings,
        TrackerSettings,
    )

    cfg = AgentConfig(
        robot_id=3,
        lcm_url="memq://r3",
        goal=(0.5, -1.0),
        token='a "quoted" \\ token',
        autostart=False,
        bridge_host="0.0.0.0",
        bridge_port=0,
        public_read=False,
        neighbours=(Neighbour(1, "ws://127.0.0.1:1"), Neighbour(2, "ws://127.0.0.1:2")),
        max_speed=0.7,
        kinematics="differential",
        pose_source="odometry",
        planner=PlannerSettings(particles=7, seed=4, lr=0.2),
        comm=CommSettings(stale_policy="predict", inject_drop=1.0),
        tracker=TrackerSettings(gain=0.0),
        obstacles=(ObstacleSpec("rectangle", (1.0, 1.0), size=(0.2, 0.3)), ObstacleSpec("circle", (0, 0), radius=1)),
    )
    text = config_to_toml(cfg)
    for section in ("planner", "comm", "tracker"):
        for f in fields(getattr(cfg, section)):
            assert f"\n{f.name} = " in text.split(f"[{section}]")[1]
    assert "[bridge]\nhost = " in text and "[limits]\nmax_speed = 0.7" in text and "[robot]\n" in text
    import tomllib

    assert config_from_dict(tomllib.loads(text), env={}) == cfg


def test_agent_and_launcher_do_not_import_experiments():
    """The agent package (robot side and launcher) imports no experiments code; the robot side no matplotlib."""
    import subprocess
    import sys

    code = (
        "import sys, agent.agent, agent.runner, agent.cli, agent.launcher, agent.scene, agent.metrics, agent.plots; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'experiments', 'matplotlib', 'pyrvo'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
