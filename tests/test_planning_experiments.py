"""Scenes, simulator, ORCA and GaBP controllers, and the `steinswarm plan` command (experiments/planning)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.errors import ExperimentError
from experiments.planning.controllers import ORCAController
from experiments.planning.scenes import PAPER_SCENES, SceneError, load_scene, parse_scene
from experiments.planning.sim import pass_rate, run_summary, simulate, step_double_integrator

ROOT = Path(__file__).resolve().parents[1]

TINY = """
name = "tiny"
bounds = [0.0, 6.0, 0.0, 3.0]
time_limit = 4.0
[[obstacles]]
shape = "circle"
center = [3.0, 2.6]
radius = 0.3
[[robots]]
start = [1.0, 1.0]
goal = [2.0, 1.0]
[[robots]]
start = [5.0, 1.5]
goal = [4.0, 1.5]
"""


def test_paper_scenes_ship_and_load():
    """The five paper scenes load by name with the robot counts of the paper."""
    counts = {s: load_scene(s).num_robots for s in PAPER_SCENES}
    assert counts == {
        "swap_rooms": 8,
        "squares_swap": 10,
        "squares_3x3_cross": 8,
        "obstacles_mix_circle": 10,
        "end_of_lessons": 12,
    }


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("bounds = [0, 1, 0]\n[[robots]]\nstart=[0,0]\ngoal=[1,1]", "bounds must be"),
        ("bounds = [0, 1, 0, 1]", "robots must be a non-empty array"),
        ("bounds = [0, 1, 0, 1]\n[[robots]]\nstart=[0,0]", r"robots\[0\] is missing 'goal'"),
        ("bounds = [0, 1, 0, 1]\n[[robots]]\nstart=[0,'a']\ngoal=[1,1]", r"robots\[0\].start must be a finite number"),
        (
            "bounds = [0, 1, 0, 1]\n[[obstacles]]\nshape='square'\ncenter=[0,0]\n[[robots]]\nstart=[0,0]\ngoal=[1,1]",
            r"obstacles\[0\].shape must be 'rectangle' or 'circle'",
        ),
        (
            "bounds = [0, 1, 0, 1]\n[[obstacles]]\nshape='circle'\ncenter=[0,0]\n[[robots]]\nstart=[0,0]\ngoal=[1,1]",
            r"obstacles\[0\] is a circle and needs 'radius'",
        ),
        ("bounds = [0, 1, 0, 1]\nspeed = 3\n[[robots]]\nstart=[0,0]\ngoal=[1,1]", "unknown top-level key 'speed'"),
        ("bounds = [0, 1, 0, 1]\nhorizon = 0\n[[robots]]\nstart=[0,0]\ngoal=[1,1]", "horizon must be an integer"),
        ("bounds = [0, 1, 0, 1", "not valid TOML"),
    ],
)
def test_scene_errors_name_file_and_key(text, message):
    """Malformed scenes raise SceneError naming the file, the key and what was expected."""
    with pytest.raises(SceneError, match=message) as info:
        parse_scene(text, "bad.toml")
    assert str(info.value).startswith("bad.toml: ")


def test_missing_scene_file_is_named(tmp_path):
    """An unknown scene name or unreadable path is reported with the shipped scene names."""
    with pytest.raises(SceneError, match="no shipped scene"):
        load_scene("nowhere")
    with pytest.raises(SceneError, match="cannot read"):
        load_scene(tmp_path / "missing.toml")


class Constant:
    """A controller that sends the same accelerations (one row per robot) at every step."""

    name = "constant"

    def __init__(self, controls):
        self.controls = np.asarray(controls, dtype=np.float64)

    def reset(self, scene, starts, goals, seed):
        pass

    def act(self, states):
        return self.controls.copy()


def test_simulator_limits_and_collision_detection():
    """The simulator clips acceleration (5) and speed (3), and flags robots whose centres come within 0.4 m."""
    x = np.array([[0.0, 0.0, 2.9, 0.0]])
    out = step_double_integrator(x, np.array([[100.0, 0.0]]), 0.1)
    assert np.linalg.norm(out[0, 2:]) == pytest.approx(3.0)
    assert out[0, 0] == pytest.approx(0.1 * (2.9 + 3.0) / 2)

    scene = parse_scene(TINY.replace("[5.0, 1.5]", "[3.0, 1.0]").replace("[4.0, 1.5]", "[1.0, 1.0]"))
    rec = simulate(scene, Constant([[3.0, 0.0], [-3.0, 0.0]]), time_limit=1.0)
    s = run_summary(scene, rec)
    assert [r["collided"] for r in s["robots"]] == [True, True]
    assert s["collision_events"] >= 1 and not any(r["reached"] for r in s["robots"])
    # 3 m/s^2 from rest for 1 s (10 steps): speed 0.3 k after step k, above 1.02 x the 2 m/s bound at steps 7-10;
    # the 3 m/s^2 bound met exactly (not above 1.02 x)
    rb = s["robots"][0]
    assert len(rec.step_ms) == 10 and rb["max_speed"] == pytest.approx(3.0)
    assert rb["max_accel"] == pytest.approx(3.0)
    assert rb["time_over_speed_bound"] == pytest.approx(0.4) and rb["time_over_accel_bound"] == 0.0


def test_simulator_limits_can_be_set_and_bound_excess_is_timed():
    """`limits` replaces the paper's (5, 3): a robot pushed at 100 m/s^2 from rest accelerates at the limit and
    is held at the speed limit; the metrics time what lies above the costs' bounds (2 m/s, 3 m/s^2)."""

    push = Constant([[100.0, 0.0], [-100.0, 0.0]])
    scene = parse_scene(TINY)
    for (accel, speed), over_speed in (((5.0, 3.0), 0.6), ((3.0, 2.0), 0.0)):
        rec = simulate(scene, push, time_limit=1.0, limits=(accel, speed))
        rb = run_summary(scene, rec)["robots"][0]
        assert rb["max_speed"] == pytest.approx(speed)
        assert rb["max_accel"] == pytest.approx(accel)
        # 5 m/s^2: above 2.04 m/s from step 5 (2.5 m/s) on, 6 of 10 steps; the acceleration above 3.06 for the
        # 6 steps until 3 m/s, then 0
        assert rb["time_over_speed_bound"] == pytest.approx(over_speed)
        assert rb["time_over_accel_bound"] == pytest.approx(0.6 if accel == 5.0 else 0.0)
    with pytest.raises(ValueError, match="limits must be two finite numbers > 0"):
        simulate(scene, push, time_limit=0.1, limits=(0.0, 2.0))


def test_orca_reaches_goal_in_free_space():
    """ORCA (pyrvo) drives two robots straight to goals in free space and stops there."""
    scene = parse_scene(TINY)
    rec = simulate(scene, ORCAController(0.2), time_limit=4.0)
    s = run_summary(scene, rec)
    assert all(r["reached"] for r in s["robots"])
    assert all(r["path_length"] == pytest.approx(1.0, abs=0.2) for r in s["robots"])


def test_orca_head_on_keeps_radius():
    """Two ORCA robots (0.4 m radius) passing head-on stay at least 2 x 0.4 m apart (up to tracking error)."""
    scene = parse_scene(TINY.replace("[2.0, 1.0]", "[5.0, 1.05]").replace("[4.0, 1.5]", "[1.0, 1.0]"))
    rec = simulate(scene, ORCAController(0.4), time_limit=4.0)
    s = run_summary(scene, rec)
    assert min(r["min_separation"] for r in s["robots"]) > 0.7


def test_pass_rate_counts_collided_robots_as_failures():
    """Pass rate at a threshold counts robots within it that never collided."""
    runs = [{"robots": [{"final_distance": 0.1, "collided": False}, {"final_distance": 0.1, "collided": True}]}]
    rate = pass_rate(runs, np.array([0.0, 0.2]))
    assert rate.tolist() == [0.0, 0.5]


def test_gabp_moves_towards_goal():
    """GaBP (few iterations) brings two robots in free space closer to their goals without collision."""
    from experiments.planning.gabp import GaBPController

    scene = parse_scene(TINY)
    rec = simulate(scene, GaBPController(iterations=5), time_limit=3.0)
    s = run_summary(scene, rec)
    assert all(r["final_distance"] < 0.5 for r in s["robots"])
    assert not any(r["collided"] for r in s["robots"])


LONG = """
name = "long"
bounds = [0.0, 14.0, 0.0, 3.0]
time_limit = 4.0
[[robots]]
start = [1.0, 1.5]
goal = [13.0, 1.5]
"""


def test_gabp_bound_factor_jacobian_matches_finite_differences():
    """The GaBP bound residuals' Jacobian (speed and control hinges) against central differences, at controls
    where some bounds are active and some not (away from the kinks)."""
    import torch

    from experiments.planning.gabp import GaBPController

    scene = parse_scene(TINY)
    ctl = GaBPController()
    ctl.reset(scene, np.zeros((2, 4)), np.ones((2, 2)), seed=0)
    x0 = torch.tensor([[1.0, 1.0, 1.5, 0.5], [5.0, 1.5, -1.9, 0.3]], dtype=torch.float64)
    mu = 2.5 * torch.randn((2, 2 * ctl.t), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    h, jac = ctl._bound_jac(mu, x0)
    assert (h > 0).any() and (h == 0).any()
    eps = 1e-6
    fd = torch.zeros_like(jac)
    for i in range(mu.shape[1]):
        d = torch.zeros_like(mu)
        d[:, i] = eps
        fd[:, :, i] = (ctl._bound_jac(mu + d, x0)[0] - ctl._bound_jac(mu - d, x0)[0]) / (2 * eps)
    torch.testing.assert_close(jac, fd, atol=1e-6, rtol=1e-5)


def test_gabp_keeps_to_the_costs_speed_bound():
    """A GaBP robot with a goal 12 m away drives at about the cost's soft bound of 2 m/s (a squared-hinge penalty
    allows a little more), not at the simulator's limit of 3 m/s."""
    from experiments.planning.gabp import GaBPController

    scene = parse_scene(LONG)
    rec = simulate(scene, GaBPController(iterations=20), time_limit=4.0)
    (r,) = run_summary(scene, rec)["robots"]
    assert 1.8 < r["max_speed"] < 2.2, r["max_speed"]


def test_plan_command_end_to_end(tmp_path):
    """`steinswarm plan` on a scene file writes the results JSON schema and the figures."""
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "steinswarm", "plan", "--scene", str(scene), "--method", "svbp,orca", "--runs", "1"]
    cmd += ["--particles", "8", "--iterations", "3", "--time-limit", "1.0", "--out", str(out)]
    cmd += ["--json", str(tmp_path / "r.json")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "[2/2] tiny orca seed 0" in proc.stdout
    data = json.loads((tmp_path / "r.json").read_text())
    assert [r["method"] for r in data["runs"]] == ["svbp", "orca"]
    for run in data["runs"]:
        assert {"scene", "method", "seed", "step_ms_median", "step_ms_max", "robots"} <= set(run)
        for rb in run["robots"]:
            assert set(rb) >= {"reached", "time_to_goal", "path_length", "final_distance", "min_separation", "collided"}
    for name in ("pass_rate.png", "path_time.png", "traj_tiny_svbp.png", "traj_tiny_orca.png"):
        assert (out / name).stat().st_size > 1000
    bad = subprocess.run(
        [*cmd[:4], "--scene", "nope"], env=env, capture_output=True, text=True, timeout=60, check=False
    )
    assert bad.returncode == 2 and "no shipped scene" in bad.stderr
    for flags, message in [
        (["--reseed", "8"], "--reseed must be in [0, --particles)"),  # 8 particles
        (["--swirl", "2"], "--swirl must be in (-pi/2, pi/2) rad"),
        (["--step-size", "0"], "--step-size must be a finite number > 0"),
        (["--obstacle-swirl", "-1.6"], "--obstacle-swirl must be in (-pi/2, pi/2) rad"),
        (["--obstacle-weight", "nan"], "--obstacle-weight must be a finite number > 0"),
        (["--obstacle-power", "0.5"], "--obstacle-power must be in [1, 6]"),
        (["--score-clip", "-1"], "--score-clip must be a finite number >= 0"),
        (["--init-iterations", "-1"], "--init-iterations must be in [0, 10000]"),
        (["--score-clip-hold", "inf"], "--score-clip-hold must be a finite number >= 0"),
        (["--sim-limits", "3"], "--sim-limits must be ACCEL,SPEED"),
    ]:
        bad = subprocess.run([*cmd, *flags], env=env, capture_output=True, text=True, timeout=60, check=False)
        assert bad.returncode == 2 and message in bad.stderr, bad.stderr


def test_gabp_takes_the_shared_obstacle_cost():
    """`make_controller("gabp", costs=...)` (what `steinswarm plan --obstacle-power/--obstacle-weight` passes to SVBP
    and GaBP alike) sets GaBP's cost; an option only SVBP has is refused, naming it."""
    from experiments.planning.controllers import make_controller

    ctrl = make_controller("gabp", costs={"obstacle_power": 4.0, "obstacle_weight": (1e5, 1e5 * 5 / 6)})
    assert ctrl.w.obstacle_power == 4.0 and ctrl.w.obstacle_weight == (1e5, 1e5 * 5 / 6)
    assert make_controller("gabp").w.obstacle_power == 1.3  # the paper's by default
    with pytest.raises(ExperimentError, match=r"gabp takes only costs, got \['step_size'\]"):
        make_controller("gabp", step_size=0.1)
