"""The planners compared in paper section VI, behind one `Controller` interface (`experiments.planning.sim`).

- `svbp`: SVBP-MPC (`runtime.mpc`), all robots in one batched step (mathematically the per-robot update).
- `stein`: single-robot Stein MPC: the same planner with no inter-robot factors (a reference, not a baseline
  of the paper).
- `gabp`: Gaussian BP over control sequences with costs linearized about the mean (`experiments.planning.gabp`).
- `orca`, `orca-0.4`: ORCA through PyPI `pyrvo` (RVO2) with a 0.2 m or 0.4 m radius. ORCA returns a velocity; the
  acceleration sent to the double integrator is (v_orca - v) / dt (the simulator clips it to norm 5).
"""

from __future__ import annotations

import math

import numpy as np

from experiments.errors import ExperimentError
from experiments.planning.scenes import Scene

METHODS = ("svbp", "gabp", "orca", "orca-0.4", "stein")


class SVBPController:
    def __init__(self, particles: int = 50, iterations: int = 30, stein_only: bool = False, **options):
        self.name = "stein" if stein_only else "svbp"
        self.particles = particles
        self.iterations = iterations
        self.stein_only = stein_only
        self.options = options

    def reset(self, scene: Scene, starts: np.ndarray, goals: np.ndarray, seed: int) -> None:
        from runtime.mpc import SVBPMPC, MPCConfig
        from runtime.problem import CostWeights, Obstacles

        opts = dict(self.options)
        backend = opts.pop("backend", "numba")
        if backend == "torch":  # one thread, as on a robot (and the runs of a sweep share the cores)
            import torch

            torch.set_num_threads(1)
        costs = CostWeights(**opts.pop("costs", {}))
        if self.stein_only:
            opts["comm_radius"] = 1e-9  # no neighbours: independent Stein MPC per robot
        cfg = MPCConfig(
            particles=self.particles,
            iterations=self.iterations,
            horizon=scene.horizon,
            dt=scene.dt,
            costs=costs,
            **opts,
        )
        self.mpc = SVBPMPC(cfg, Obstacles.from_specs(scene.obstacles), seed=seed, backend=backend)
        self.mpc.reset(starts, goals)

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.mpc(states).astype(np.float64)

    def plan(self) -> np.ndarray:
        return self.mpc.planner.trajectory(self.mpc.state).astype(np.float64)


class ORCAController:
    """ORCA (RVO2 via `pyrvo`): preferred velocity towards the goal at up to `max_speed`, slowing on arrival."""

    def __init__(self, radius: float = 0.2, max_speed: float = 2.0, time_horizon: float = 2.0):
        self.radius = radius
        self.name = "orca" if radius == 0.2 else f"orca-{radius:g}"
        self.max_speed = max_speed
        self.time_horizon = time_horizon

    def reset(self, scene: Scene, starts: np.ndarray, goals: np.ndarray, seed: int) -> None:
        import pyrvo

        self.dt = scene.dt
        self.goals = goals
        r = len(starts)
        sim = pyrvo.RVOSimulator(
            scene.dt, 10.0, max(r, 1), self.time_horizon, 1.0, self.radius, self.max_speed, pyrvo.Vector2(0.0, 0.0)
        )
        for p in starts:
            sim.add_agent((float(p[0]), float(p[1])))
        for o in scene.obstacles:
            cx, cy = o.center
            if o.shape == "rectangle":
                hx, hy = o.size[0] / 2, o.size[1] / 2
                poly = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
            else:  # circumscribed 16-gon, counter-clockwise
                n = 16
                rr = o.radius / math.cos(math.pi / n)
                poly = [
                    (cx + rr * math.cos(2 * math.pi * k / n), cy + rr * math.sin(2 * math.pi * k / n)) for k in range(n)
                ]
            sim.add_obstacle(poly)
        sim.process_obstacles()
        self.sim = sim

    def act(self, states: np.ndarray) -> np.ndarray:
        sim = self.sim
        for i, x in enumerate(states):
            sim.set_agent_position(i, (float(x[0]), float(x[1])))
            sim.set_agent_velocity(i, (float(x[2]), float(x[3])))
            to_goal = self.goals[i] - x[:2]
            d = float(np.linalg.norm(to_goal))
            # arrive without overshoot: no faster than the simulator's deceleration (5 m/s^2) can stop in d
            speed = min(self.max_speed, d / self.dt, math.sqrt(2.0 * 4.0 * d))
            pref = to_goal / d * speed if d > 1e-9 else np.zeros(2)
            sim.set_agent_pref_velocity(i, (float(pref[0]), float(pref[1])))
        sim.do_step()
        v = np.array([sim.get_agent_velocity(i).to_tuple() for i in range(len(states))])
        return (v - states[:, 2:]) / self.dt


def make_controller(method: str, particles: int = 50, iterations: int = 30, **options):
    if method == "svbp":
        return SVBPController(particles, iterations, **options)
    if method == "stein":
        return SVBPController(particles, iterations, stein_only=True, **options)
    if method == "orca":
        return ORCAController(0.2)
    if method == "orca-0.4":
        return ORCAController(0.4)
    if method == "gabp":
        from experiments.planning.gabp import GaBPController
        from runtime.problem import CostWeights

        unknown = set(options) - {"costs"}
        if unknown:
            raise ExperimentError(f"gabp takes only costs, got {sorted(unknown)}")
        return GaBPController(costs=CostWeights(**options["costs"]) if "costs" in options else None)
    raise ExperimentError(f"unknown method {method!r} (expected one of {', '.join(METHODS)})")
