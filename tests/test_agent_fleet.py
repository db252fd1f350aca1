"""The fleet file (agent/fleet.py): parsing, the errors naming the entry, the neighbours it gives an agent, and
`steinswarm agent --fleet` refusing a bad one."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from agent.config import AgentConfig, Neighbour
from agent.fleet import Fleet, FleetEntry, FleetError, apply_fleet, fleet_to_toml, load_fleet, read_fleet

REPO = Path(__file__).resolve().parent.parent

GOOD = """
[arena]
bounds = [-1.5, 1.5, -2, 2]

[[robot]]
id = 1
url = "ws://192.168.1.11:9090"
start = [0.0, -1.1, 1.5708]

[[robot]]
id = 2
url = "ws://robot2.local"
start = [1, 2]

[[robot]]
id = 7
url = "wss://[fd00::7]:9443/"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    return p


def test_a_fleet_file_with_arena_starts_and_urls(tmp_path):
    path = write(tmp_path, GOOD)
    assert load_fleet(path) == [
        FleetEntry(1, "ws://192.168.1.11:9090", (0.0, -1.1, 1.5708)),
        FleetEntry(2, "ws://robot2.local", (1.0, 2.0, 0.0)),
        FleetEntry(7, "wss://[fd00::7]:9443/", None),
    ]
    fleet = read_fleet(path)
    assert fleet.arena == (-1.5, 1.5, -2.0, 2.0)
    assert read_fleet(write(tmp_path, fleet_to_toml(fleet))) == fleet  # written back, read back equal


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            '[[robot]]\nid = 1\nurl = "ws://a:1"\n[[robot]]\nid = 1\nurl = "ws://b:1"',
            r"robot\[1\] \(id 1\): id 1 is already robot\[0\]'s",
        ),
        (
            '[[robot]]\nid = 1\nurl = "ws://a:1"\n[[robot]]\nid = 2\nurl = "WS://A:1/"',
            r"robot\[1\] \(id 2\): url WS://A:1/ is already robot\[0\]'s",
        ),
        (
            '[[robot]]\nid = 1\nurl = "ws://a:1"\nport = 3',
            r"robot\[0\] \(id 1\): unknown key 'port'; known keys: id, url, start",
        ),
        ("robots = []", r"fleet: unknown key 'robots'; known keys: robot, arena"),
        (
            '[[robot]]\nid = 3\nurl = "http://a:1"',
            r"robot\[0\] \(id 3\): url 'http://a:1' must start with ws:// or wss://",
        ),
        ('[[robot]]\nid = 3\nurl = "ws://a:99999"', r"robot\[0\] \(id 3\): url 'ws://a:99999' is not a valid URL"),
        ('[[robot]]\nid = 3\nurl = "ws://:9090"', r"robot\[0\] \(id 3\): url 'ws://:9090' names no host"),
        (
            '[[robot]]\nid = 3\nurl = "ws://a:9090/x?y=1"',
            r"robot\[0\] \(id 3\): url 'ws://a:9090/x\?y=1' must be ws://HOST\[:PORT\]",
        ),
        ("[[robot]]\nid = 3\nurl = 5", r"robot\[0\] \(id 3\): url must be a string"),
        ('[[robot]]\nurl = "ws://a:1"', r"robot\[0\]: id is missing"),
        ('[[robot]]\nid = -1\nurl = "ws://a:1"', r"robot\[0\] \(id -1\): id must be a non-negative integer, got -1"),
        (
            '[[robot]]\nid = 1\nurl = "ws://a:1"\nstart = [1]',
            r"robot\[0\] \(id 1\): start must be \[x, y\] or \[x, y, theta\]",
        ),
        (
            '[[robot]]\nid = 1\nurl = "ws://a:1"\nstart = [1, nan]',
            r"robot\[0\] \(id 1\): start\[1\] must be a finite number",
        ),
        (
            '[arena]\nbounds = [1, 0, 0, 1]\n[[robot]]\nid = 1\nurl = "ws://a:1"',
            r"arena: bounds must have x_min < x_max",
        ),
        ('[arena]\nsize = 3\n[[robot]]\nid = 1\nurl = "ws://a:1"', r"arena: unknown key 'size'"),
        ("", r"fleet: no \[\[robot\]\] entries"),
        ("[[robot]\n", r"not valid TOML"),
    ],
)
def test_bad_fleet_files_are_refused_naming_the_entry(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(FleetError, match=message) as info:
        read_fleet(path)
    assert str(info.value).startswith(str(path))  # and the file
    with pytest.raises(FleetError, match="cannot read fleet file"):
        read_fleet(tmp_path / "missing.toml")


def test_apply_fleet_gives_every_other_robot_with_the_config_overriding():
    fleet = Fleet((FleetEntry(1, "ws://a:1"), FleetEntry(2, "ws://b:2"), FleetEntry(3, "ws://c:3")))
    cfg = AgentConfig(robot_id=2, neighbours=(Neighbour(3, "ws://10.0.0.3:9"), Neighbour(9, "ws://z:9")))
    got = apply_fleet(cfg, fleet)
    assert got.neighbours == (Neighbour(1, "ws://a:1"), Neighbour(3, "ws://10.0.0.3:9"), Neighbour(9, "ws://z:9"))
    assert apply_fleet(AgentConfig(robot_id=1), fleet).neighbours == (
        Neighbour(2, "ws://b:2"),
        Neighbour(3, "ws://c:3"),
    )


def test_agent_cli_refuses_a_bad_fleet_in_one_line(tmp_path):
    cfg = tmp_path / "robot.toml"
    cfg.write_text('robot_id = 1\nlcm_url = "memq://x"\n')
    fleet = write(tmp_path, '[[robot]]\nid = 1\nurl = "ws://a:1"\n[[robot]]\nid = 1\nurl = "ws://b:1"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "steinswarm", "agent", "--config", str(cfg), "--fleet", str(fleet)],
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [f"error: {fleet}: robot[1] (id 1): id 1 is already robot[0]'s"]
