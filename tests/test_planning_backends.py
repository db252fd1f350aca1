"""The planner's two backends: the numba kernels (`runtime.mpc.Planner`) and plain torch with autograd
(`runtime.mpc_torch.TorchPlanner`) give the same SVBP-MPC update on the same state, and an agent runs either."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.config import AgentConfig, ConfigError, PlannerSettings
from agent.core import AgentCore
from runtime.errors import GraphError
from runtime.mpc import MPCConfig, PlanState, make_planner
from runtime.problem import CostWeights, Obstacles

FIELDS = ("controls", "pos", "vel", "log_phi", "score_phi", "log_in")


def _pair(dynamics: str, weighting: str, bandwidth="median", bandwidth_scale=1.0):
    costs = CostWeights(control_rate=0.7)  # every cost term on
    cfg = MPCConfig(
        particles=12,
        horizon=6,
        dynamics=dynamics,
        dt=0.2,
        weighting=weighting,
        bandwidth=bandwidth,
        bandwidth_scale=bandwidth_scale,
        costs=costs,
    )
    obs = Obstacles.make([((1.0, 0.5), (0.4, 0.4))], [((0.3, 1.0), 0.3)], np.float64)
    return make_planner(cfg, obs, "numba", np.float64), make_planner(cfg, obs, "torch", np.float64)


def _start(planner, n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """n robots close together (every pair interacts through the collision factor), swapping sides."""
    ang = [2 * math.pi * i / n for i in range(n)]
    start = np.zeros((n, planner.state_dim))
    start[:, :2] = [[0.4 * math.cos(a), 0.4 * math.sin(a)] for a in ang]
    return start, -2.0 * start[:, :2]


def assert_states_close(a: PlanState, b: PlanState, tol: float = 1e-9) -> None:
    for name in FIELDS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=tol, atol=tol, err_msg=name)
    assert (a.opt is None) == (b.opt is None)
    if a.opt is not None:
        np.testing.assert_allclose(a.opt.m, b.opt.m, rtol=tol, atol=tol)
        np.testing.assert_allclose(a.opt.v, b.opt.v, rtol=tol, atol=1e-15)
        assert a.opt.t == b.opt.t


@pytest.mark.parametrize("dynamics", ["double", "single"])
@pytest.mark.parametrize("weighting", ["uniform", "belief"])
def test_backends_agree_on_swarm_and_robot_steps(dynamics, weighting):
    """From one state, both backends compute the same rollout, unary and score, the same 3 centralized
    iterations (messages, Stein moves, Adam moments, culling counts) and the same decentralized iteration."""
    fast, readable = _pair(dynamics, weighting)
    start, goal = _start(fast)
    state = fast.init(start, goal, np.random.default_rng(0))
    assert_states_close(state, readable.init(start, goal, np.random.default_rng(0)))  # evaluate agrees

    a, info_a = fast.swarm_steps(state, 3)
    b, info_b = readable.swarm_steps(state, 3)
    assert info_a == info_b and info_a["near"] > 0  # the collision factor is active
    assert_states_close(a, b)

    one = PlanState(*(x[:1] for x in a[:7]), a.log_in[:1, 1:], None)
    nb = fast.neighbour_data(a, 0, [1, 2])
    ra, ia = fast.robot_step(one, nb)
    rb, ib = readable.robot_step(one, nb)
    assert ia == ib and ia["near"] > 0
    assert_states_close(ra, rb)


def test_backends_agree_without_neighbours_and_with_a_fixed_bandwidth():
    """The move without messages (no neighbour, or no pair within the radius) and a fixed RBF bandwidth."""
    fast, readable = _pair("double", "uniform", bandwidth=0.7)
    start, goal = _start(fast, 2)
    state = fast.init(start, goal, np.random.default_rng(1))
    mask = np.zeros((2, 2), bool)
    assert_states_close(fast.swarm_steps(state, 2, mask)[0], readable.swarm_steps(state, 2, mask)[0])
    one = PlanState(*(x[:1] for x in state[:7]), state.log_in[:1, :0], None)
    nb = fast.neighbour_data(state, 0, [])
    (ra, ia), (rb, ib) = fast.robot_step(one, nb), readable.robot_step(one, nb)
    assert ia == ib == {"slabs": 0, "near": 0}
    assert_states_close(ra, rb)


def test_backends_agree_with_a_scaled_median_bandwidth():
    """`bandwidth_scale` multiplies the median heuristic's h in both backends (and changes the move: a narrower
    kernel repels less and shares less of the others' scores)."""
    fast, readable = _pair("double", "uniform", bandwidth_scale=0.7)
    start, goal = _start(fast)
    state = fast.init(start, goal, np.random.default_rng(2))
    a, b = fast.swarm_steps(state, 2)[0], readable.swarm_steps(state, 2)[0]
    assert_states_close(a, b)
    plain = _pair("double", "uniform")[0].swarm_steps(state, 2)[0]
    assert np.abs(plain.controls - a.controls).max() > 1e-4
    with pytest.raises(GraphError, match="bandwidth_scale"):
        MPCConfig(bandwidth_scale=0.0)


def test_backends_agree_with_a_kernel_width_per_robot():
    """`Planner.shift(..., wide=mask)` gives the masked robots `stall_bandwidth_scale` and the others
    `bandwidth_scale` (`PlanState.scale`), both backends use them (float64, to 1e-9), and a robot's first move
    depends on its own width only: the narrow robot moves as in the all-narrow state, the wide ones do not."""
    cfg = replace(_pair("double", "uniform")[0].config, bandwidth_scale=0.7, stall_bandwidth_scale=2.0)
    obs = Obstacles.make([((1.0, 0.5), (0.4, 0.4))], [((0.3, 1.0), 0.3)], np.float64)
    fast, readable = make_planner(cfg, obs, "numba", np.float64), make_planner(cfg, obs, "torch", np.float64)
    start, goal = _start(fast)
    state = fast.init(start, goal, np.random.default_rng(4))
    assert state.scale is None
    np.testing.assert_array_equal(fast.scales(state), [0.7, 0.7, 0.7])
    mixed = fast.shift(state, start, steps=0, wide=np.array([True, False, True]))
    np.testing.assert_array_equal(mixed.scale, [2.0, 0.7, 2.0])
    a, b = fast.swarm_steps(mixed, 2)[0], readable.swarm_steps(mixed, 2)[0]
    assert_states_close(a, b)
    np.testing.assert_array_equal(a.scale, mixed.scale)  # carried through the steps
    narrow = fast.swarm_steps(state, 1)[0].controls
    once = fast.swarm_steps(mixed, 1)[0].controls
    np.testing.assert_allclose(once[1], narrow[1], rtol=1e-12, atol=1e-12)
    assert np.abs(once[[0, 2]] - narrow[[0, 2]]).max() > 1e-4
    one = PlanState(*(x[:1] for x in a[:7]), a.log_in[:1, 1:], None, a.scale[:1])
    nb = fast.neighbour_data(a, 0, [1, 2])
    assert_states_close(fast.robot_step(one, nb)[0], readable.robot_step(one, nb)[0])
    assert (
        np.abs(fast.robot_step(one, nb)[0].controls - fast.robot_step(one._replace(scale=None), nb)[0].controls).max()
        > 1e-4
    )
    assert fast.shift(mixed, start, steps=0).scale is mixed.scale  # no mask: the state's widths stay
    with pytest.raises(GraphError, match=r"state\.scale must be 3 finite numbers > 0"):
        fast.swarm_steps(mixed._replace(scale=np.array([0.7, 2.0])), 1)  # the kernels would read past it
    with pytest.raises(GraphError, match=r"wide must be a mask of shape \(3,\)"):
        fast.shift(state, start, wide=np.array([True, False]))
    for bad in ({"stall_bandwidth_scale": 0.0}, {"stall_hold": -1.0}, {"stall_hold": math.inf}):
        with pytest.raises(GraphError, match=next(iter(bad))):
            MPCConfig(**bad)


def test_backends_agree_with_a_score_cap_per_robot():
    """`Planner.shift(..., clipped=mask)` caps the unary score of the masked robots at `score_clip`
    (`PlanState.clip`; 0 for the others), both backends agree (float64, to 1e-9), and the capped move is the
    uncapped move on the capped score: each particle's grad_U log phi scaled down to the cap's norm."""
    base = _pair("double", "uniform")[0].config
    obs = Obstacles.make([((1.0, 0.5), (0.4, 0.4))], [((0.3, 1.0), 0.3)], np.float64)
    fast = make_planner(replace(base, score_clip=0.0), obs, "numba", np.float64)
    start, goal = _start(fast)
    state = fast.init(start, goal, np.random.default_rng(5))
    norms = np.linalg.norm(state.score_phi, axis=-1)  # B N
    cap = float(np.median(norms))  # half the particles are capped
    cfg = replace(base, score_clip=cap)
    fast, readable = make_planner(cfg, obs, "numba", np.float64), make_planner(cfg, obs, "torch", np.float64)
    assert state.clip is None
    np.testing.assert_array_equal(fast.clips(state), [cap] * 3)
    mixed = fast.shift(state, start, steps=0, clipped=np.array([True, False, True]))
    np.testing.assert_array_equal(mixed.clip, [cap, 0.0, cap])
    a, b = fast.swarm_steps(mixed, 2)[0], readable.swarm_steps(mixed, 2)[0]
    assert_states_close(a, b)
    np.testing.assert_array_equal(a.clip, mixed.clip)  # carried through the steps
    capped = state.score_phi * np.minimum(1.0, cap / norms)[..., None]
    capped[1] = state.score_phi[1]
    by_hand = mixed._replace(score_phi=capped, clip=np.zeros(3))
    np.testing.assert_allclose(
        fast.swarm_steps(mixed, 1)[0].controls, fast.swarm_steps(by_hand, 1)[0].controls, rtol=1e-12, atol=1e-12
    )
    uncapped = fast.swarm_steps(mixed._replace(clip=np.zeros(3)), 1)[0].controls
    assert np.abs(fast.swarm_steps(mixed, 1)[0].controls[[0, 2]] - uncapped[[0, 2]]).max() > 1e-4
    one = PlanState(*(x[:1] for x in a[:7]), a.log_in[:1, 1:], None, None, a.clip[:1])
    nb = fast.neighbour_data(a, 0, [1, 2])
    assert_states_close(fast.robot_step(one, nb)[0], readable.robot_step(one, nb)[0])
    assert fast.shift(mixed, start, steps=0).clip is mixed.clip  # no mask: the state's caps stay
    with pytest.raises(GraphError, match=r"state\.clip must be 3 finite numbers >= 0"):
        fast.swarm_steps(mixed._replace(clip=np.array([cap, -1.0, cap])), 1)
    with pytest.raises(GraphError, match=r"clipped must be a mask of shape \(3,\)"):
        fast.shift(state, start, clipped=np.array([True]))
    for bad in ({"score_clip": -1.0}, {"score_clip": math.nan}, {"score_clip_hold": math.inf}):
        with pytest.raises(GraphError, match=next(iter(bad))):
            MPCConfig(**bad)


def test_both_backends_check_their_input():
    """Bad neighbour shapes, NaN positions and an unknown backend are refused with the expected shape named."""
    fast, readable = _pair("single", "uniform")
    start, goal = _start(fast, 1)
    for planner in (fast, readable):
        state = planner.init(start, goal, np.random.default_rng(0), neighbour_slots=0)
        nb = planner.neighbour_data(planner.init(*_start(planner), np.random.default_rng(0)), 0, [1])
        with pytest.raises(GraphError, match=r"\(K, M, 7, 2\)"):
            planner.robot_step(state, nb._replace(positions=nb.positions[:, :, :3]))
        with pytest.raises(GraphError, match="finite"):
            planner.robot_step(state, nb._replace(positions=np.full_like(nb.positions, np.nan)))
        with pytest.raises(GraphError, match="iterations must be an integer >= 1"):
            planner.swarm_steps(planner.init(*_start(planner), np.random.default_rng(0)), 0)
    with pytest.raises(GraphError, match="planner backend must be one of numba, torch, got 'cuda'"):
        make_planner(MPCConfig(), backend="cuda")


def test_an_agent_plans_the_same_with_either_backend():
    """An agent core configured with `planner.backend = "torch"` publishes the same summaries and tracks the same
    plan as the default numba core (float32, so to single-precision rounding)."""
    cores = [
        AgentCore(AgentConfig(robot_id=1, goal=(1.0, 0.5), planner=PlannerSettings(backend=b)))
        for b in ("numba", "torch")
    ]
    assert [c.planner.backend for c in cores] == ["numba", "torch"]
    for core in cores:
        core.initialize(0.0, (0.0, 0.0))
        for _ in range(5):
            core.iterate(0.0, (0.0, 0.0))
        core.control_step(0.25, (0.02, 0.01))
        core.iterate(0.25, (0.02, 0.01))
        core.update_plan()
    a, b = (c.summary for c in cores)
    np.testing.assert_allclose(a.positions, b.positions, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a.log_unary, b.log_unary, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(cores[0].plan[0], cores[1].plan[0], rtol=1e-4, atol=1e-4)
    with pytest.raises(ConfigError, match="backend"):
        PlannerSettings(backend="cuda")


def test_closed_loop_runs_agree_between_backends():
    """A short closed-loop run (SVBP-MPC controlling simulated double integrators on a paper scene) applies the same
    controls with either backend on the same seed, to float32 rounding."""
    from experiments.planning.controllers import make_controller
    from experiments.planning.scenes import load_scene
    from experiments.planning.sim import step_double_integrator

    scene = load_scene("swap_rooms")
    starts, goals = np.asarray(scene.starts, float), np.asarray(scene.goals, float)
    x0 = np.concatenate([starts, np.zeros_like(starts)], 1)
    runs = []
    for backend in ("numba", "torch"):
        # Adam step 0.02, not the default 0.05, and 6 control steps: float32 rounding differences between the
        # backends grow over a closed loop, with the step and with a narrower kernel (at 0.05 some controls differ
        # by more than 1e-3 after 8 steps; at 0.02 with the default kernel 0.7 by 4e-7 at the first step, 3e-4 at
        # the sixth and 5e-3 at the eighth)
        ctrl = make_controller("svbp", particles=16, iterations=5, backend=backend, step_size=0.02)
        ctrl.reset(scene, x0, goals, seed=3)
        x, applied = x0.copy(), []
        for _ in range(6):
            u = ctrl.act(x)
            applied.append(u)
            x = step_double_integrator(x, u, scene.dt)
        runs.append((np.array(applied), x))
    np.testing.assert_allclose(runs[0][0], runs[1][0], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(runs[0][1], runs[1][1], rtol=1e-4, atol=1e-4)
    assert np.abs(runs[0][0]).max() > 0.1  # the robots were driven


def test_plan_command_with_the_torch_backend(tmp_path):
    """`steinswarm plan --backend torch` runs a scene end to end and reports it like the default backend."""
    import json
    import subprocess
    import sys

    from tests.hwtest_util import REPO_ROOT

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "steinswarm", "plan", "--scene", "swap_rooms", "--method", "svbp", "--runs", "1"]
    cmd += ["--backend", "torch", "--particles", "8", "--iterations", "3", "--time-limit", "1.0", "--out", str(out)]
    cmd += ["--json", str(tmp_path / "r.json")]
    env = {**__import__("os").environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr
    (run,) = json.loads((tmp_path / "r.json").read_text())["runs"]
    assert run["method"] == "svbp" and run["step_ms_median"] > 0 and len(run["robots"]) >= 2
    bad = subprocess.run([*cmd[:4], "--backend", "cuda"], env=env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice: 'cuda'" in bad.stderr


def test_swirl_turns_each_collision_gradient_and_leaves_the_messages():
    """Known answer: with `collision_swirl` = a, every robot's collision gradient (per particle and step) is the
    plain one turned counter-clockwise by a; the messages themselves do not change. Equal and opposite for the two
    robots of a pair, so for two robots meeting head-on both push to their own right."""
    import torch

    from runtime.costs import collision_messages

    gen = torch.Generator().manual_seed(0)
    pa = 0.3 * torch.randn(1, 9, 5, 2, generator=gen, dtype=torch.float64)
    pb = 0.3 * torch.randn(1, 7, 5, 2, generator=gen, dtype=torch.float64) + 0.1
    ia, ib = torch.tensor([0]), torch.tensor([0])
    c_ab, c_ba = torch.full((1, 9), -math.log(9), dtype=torch.float64), torch.full((1, 7), -math.log(7.0))
    alpha = torch.linspace(500.0, 50.0, 4, dtype=torch.float64)
    plain = collision_messages(pa, pb, ia, ib, c_ab, c_ba, CostWeights(), alpha)
    a = 0.4
    turned = collision_messages(pa, pb, ia, ib, c_ab, c_ba, CostWeights(collision_swirl=a), alpha)
    rot = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    assert plain.near > 0 and plain.grad_b.abs().max() > 1.0
    torch.testing.assert_close(turned.log_m_b, plain.log_m_b)
    torch.testing.assert_close(turned.log_m_a, plain.log_m_a)
    torch.testing.assert_close(turned.grad_b, plain.grad_b @ rot.T)
    torch.testing.assert_close(turned.grad_a, plain.grad_a @ rot.T)
    with pytest.raises(GraphError, match=r"collision_swirl must be in \(-pi/2, pi/2\)"):
        CostWeights(collision_swirl=2.0)


def test_backends_agree_with_a_swirl():
    """The torch backend turns the position gradients (of the collision factor and of the obstacle cost) before
    carrying them through the rollout, as the kernels do."""
    costs = CostWeights(collision_swirl=0.4, obstacle_swirl=0.6)
    cfg = MPCConfig(particles=12, horizon=6, dynamics="single", dt=0.2, costs=costs)
    obs = Obstacles.make([((1.0, 0.5), (0.4, 0.4))], [((0.3, 1.0), 0.3)], np.float64)
    fast, readable = make_planner(cfg, obs, "numba", np.float64), make_planner(cfg, obs, "torch", np.float64)
    start, goal = _start(fast)
    state = fast.init(start, goal, np.random.default_rng(0))
    assert_states_close(state, readable.init(start, goal, np.random.default_rng(0)))
    unturned = make_planner(replace(cfg, costs=replace(costs, obstacle_swirl=0.0)), obs, "numba", np.float64)
    assert not np.allclose(unturned.init(start, goal, np.random.default_rng(0)).score_phi, state.score_phi)
    (a, info_a), (b, info_b) = fast.swarm_steps(state, 3), readable.swarm_steps(state, 3)
    assert info_a == info_b and info_a["near"] > 0
    assert_states_close(a, b)
    one = PlanState(*(x[:1] for x in a[:7]), a.log_in[:1, 1:], None)
    nb = fast.neighbour_data(a, 0, [1, 2])
    assert_states_close(fast.robot_step(one, nb)[0], readable.robot_step(one, nb)[0])
