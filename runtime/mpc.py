"""SVBP-MPC (paper section VI): one graph node per robot whose particles are control sequences.

Every iteration, for each robot s with particles U_s `(N, T, 2)` (controls, flattened to `(N, 2T)`):
1. roll the controls out through the (linear) dynamics: positions `(N, T+1, 2)`;
2. messages from each neighbour t through the collision factor, at s's particles (paper Eq. 4, log space):
   log m_{t->s}(x_s^i) = logsumexp_j [c_t^j + log psi(x_t^j, x_s^i)] with, at t's particles,
   - "uniform" (the paper): c_t^j = log_softmax_j(log phi_t + sum_{u != s} log m_{u->t}) (normalized),
   - "belief" (importance-corrected, docs/architecture.md): c_t^j = log_softmax_j(-log m_{s->t}(x_t^j));
3. score = grad_U [log phi_s + sum_t log m_{t->s}] (analytic, through the transposed dynamics map);
4. Stein direction (paper Eq. 6) with an RBF kernel on the control sequences, i.e. on what is optimized (a kernel
   on positions that are recomputed from the controls would never repel the controls; docs/architecture.md), and an
   Adam step;
5. roll out the moved particles and evaluate log phi and its gradient there, for the next iteration.

Between control steps the particles are warm-started by shifting one step (`shift`), and the robot executes the
first control of the highest-weight particle, w = phi * prod_t m_{t->s} (`best_control`).

Two entry points compute the same update:
- `Planner.robot_step(state, neighbours)`: ONE robot given its neighbours' belief summaries (what a decentralized
  agent has: positions `(M, T+1, 2)`, log phi + sum of incoming log messages `(M,)`, and the message from this
  robot `(M,)`, which the receiver divides out). It computes only the messages into itself.
- `Planner.swarm_step(state, mask)`: all robots at once (simulation speed); each unordered pair is evaluated once
  and serves both message directions.
`robot_step` on robot s with summaries built by `neighbour_data(state, s, ...)` from a swarm state gives exactly
the robot-s part of `swarm_step` (tested).

State arrays carry a leading robot dimension B (B = 1 for one robot). Shapes: N particles, T horizon, S state
dimension, K neighbour slots. No I/O and no torch: the state is numpy arrays (float32 by default), the numba
kernels of `runtime.fused` do the arithmetic, and the problem's constants come from `runtime.problem`, so a robot
runs its planner without importing torch. `runtime.mpc_torch.TorchPlanner` is the same planner in plain torch
(the readable backend, with the same interface); `make_planner` picks one. The one module-level state is `_WARM`,
the dtypes whose kernels `warm_up` has already loaded.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np

from runtime.errors import GraphError
from runtime.fused import (
    Collision,
    Evaluation,
    Iterated,
    Moved,
    Particles,
    SteinStep,
    as_args,
    move_evaluate,
    prepare_unary,
    robot_iteration,
    rollout_unary,
    swarm_iterations,
)
from runtime.options import SteinOptions
from runtime.problem import CostWeights, Obstacles, dynamics_kind, schedule, step_model

WEIGHTINGS = ("uniform", "belief")  # = MPCConfig.WEIGHTINGS
BACKENDS = ("numba", "torch")  # make_planner's backends
ESTIMATES = ("best", "mode_mean")  # = MPCConfig.estimate's choices


@dataclass(frozen=True)
class MPCConfig(SteinOptions):
    """The planner's settings: the shared Stein options (`runtime.options`; Adam only, the fused kernels
    implement it) and these."""

    WEIGHTINGS: ClassVar[tuple[str, ...]] = ("uniform", "belief")
    OPTIMIZERS: ClassVar[tuple[str, ...]] = ("adam",)

    weighting: str = "uniform"
    # Adam's learning rate (0.01 in the paper's code; 0.05 with re-seeding: every robot of the five scenes arrives,
    # on shorter paths, docs/planning.md)
    step_size: float = 0.05
    particles: int = 50
    iterations: int = 30  # SVBP iterations per control step
    init_iterations: int = 0  # extra iterations before the first control (the real robots use 15)
    horizon: int = 20
    dt: float = 0.1
    dynamics: str = "double"  # "double" (acceleration control) or "single" (velocity control)
    init_std: float = 0.5  # initial controls ~ N(0, init_std^2)
    shift_fill: str = "zero"  # the control appended when shifting: "zero" or "last"
    # exploration (not in the paper): at each warm start of a stalled robot (`StallWatch`: farther than
    # stall_distance from its goal, and within stall_radius of where it stood for stall_time s) the `reseed`
    # lowest-weight particles are replaced by fresh ones that drive at a random heading and speed
    # (`Planner.seed_controls`), so a robot held in a local minimum (a wall between it and its goal) keeps trying
    # ways out; the Stein iterations of the step refine them. Moving robots keep their particles (and their
    # neighbours see no stray particles in their messages).
    reseed: int = 3  # at most particles - 1 are re-drawn; 0: the paper's planner
    stall_distance: float = 0.5  # m
    stall_radius: float = 0.3  # m
    stall_time: float = 1.0  # s
    # the Stein kernel's width per robot (not in the paper): the median heuristic's bandwidth times
    # `bandwidth_scale` (SteinOptions) for a robot on its way, times `stall_bandwidth_scale` for one that is
    # stalled (or was within the last `stall_hold` s). The narrow kernel lets each particle follow its own score
    # and keeps a robot's particle cloud, and the room its neighbours leave it, tight; the wide one spreads a
    # stalled robot's particles round the obstacle in its way (docs/planning.md, "The kernel's width per robot")
    bandwidth_scale: float = 0.7
    stall_bandwidth_scale: float = 2.5  # (2 left 4 of 480 robots short on seeds 10-19, docs/planning.md)
    stall_hold: float = 0.0  # s (3 s left robots of end_of_lessons short: widened next to a parked one)
    # a cap on the norm of each particle's unary score grad_U log phi (over its 2T controls; not in the paper), for
    # the robots on their way: those not stalled within the last `score_clip_hold` s (`Planner.shift`'s `clipped`;
    # 0: no cap). The obstacle cost's steep margin (power 1.3 at weight 15000) gives a particle that touches it a
    # score of 10^3-10^4 against the goal terms' 10-100: it bounces at the margin instead of sliding along it, and
    # in the Stein sum it drives the particles near it. Capped, the particles of a lone robot among obstacles get
    # near the best plan in a few hundred iterations instead of never. A stalled robot keeps the full push, which
    # helps it round the obstacle in its way (docs/planning.md, "A cap on the unary score")
    score_clip: float = 200.0
    score_clip_hold: float = 3.0  # s
    # what is executed: "best" (the highest-weight particle, the paper) or "mode_mean" (the weighted mean of the
    # particles near it, kernel exp(-d^2 / (estimate_bandwidth * median d^2)) on the trajectories: the mean of the
    # best mode, without the sampling wiggle of a single particle and without averaging across modes)
    estimate: str = "best"
    estimate_bandwidth: float = 0.5
    comm_radius: float = 10.0  # robots closer than this (start positions) are neighbours in swarm_step
    costs: CostWeights = field(default_factory=CostWeights)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("particles", "horizon"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise GraphError(f"{name} must be an integer >= 1, got {v!r}")
        if self.particles < 2:
            raise GraphError(f"particles must be >= 2 (SVGD needs a set), got {self.particles}")
        for name in ("iterations", "init_iterations", "reseed"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise GraphError(f"{name} must be an integer >= 0, got {v!r}")
        positive = ("dt", "init_std", "comm_radius", "stall_distance", "stall_radius", "stall_time")
        nonneg = ("stall_hold", "score_clip", "score_clip_hold")
        for names, bound, ok in (
            ((*positive, "stall_bandwidth_scale"), "> 0", (0.0).__lt__),
            (nonneg, ">= 0", (0.0).__le__),
        ):
            for name in names:
                v = getattr(self, name)
                if not (isinstance(v, int | float) and math.isfinite(v) and ok(v)):
                    raise GraphError(f"{name} must be a finite number {bound}, got {v!r}")
        if self.shift_fill not in ("zero", "last"):
            raise GraphError(f"shift_fill must be 'zero' or 'last', got {self.shift_fill!r}")
        if self.estimate not in ESTIMATES:
            raise GraphError(f"estimate must be one of {', '.join(ESTIMATES)}, got {self.estimate!r}")
        v = self.estimate_bandwidth
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise GraphError(f"estimate_bandwidth must be a finite number > 0, got {v!r}")
        dynamics_kind(self.dynamics)


class Adam(NamedTuple):
    """Adam's moments of the controls and its step count (what a warm start shifts along with the controls)."""

    m: np.ndarray  # B N 2T
    v: np.ndarray  # B N 2T
    t: int


class PlanState(NamedTuple):
    controls: np.ndarray  # B N 2T (time-major: u_0x, u_0y, u_1x, ...)
    start: np.ndarray  # B S
    goal: np.ndarray  # B 2
    pos: np.ndarray  # B N 2(T+1): rollout positions, k = 0..T
    vel: np.ndarray  # B N 2Tv
    log_phi: np.ndarray  # B N
    score_phi: np.ndarray  # B N 2T: grad_U log phi
    log_in: np.ndarray  # B K N: log m_{t->s} at s's particles, from the last iteration
    opt: Adam | None
    # B: each robot's factor on the median heuristic's bandwidth, set by `Planner.shift` from a `StallWatch`'s
    # `recent` mask; None: `config.bandwidth_scale` for all
    scale: np.ndarray | None = None
    # B: each robot's cap on its unary score norm (0: none), set by `Planner.shift` from its `clipped` mask;
    # None: `config.score_clip` for all
    clip: np.ndarray | None = None


@dataclass
class StallWatch:
    """Which robots are stalled (for `Planner.shift`'s re-seeding): farther than `distance` m from their goals and
    within `radius` m of where they stood for `time` s. A robot that slides along a wall, round to a gap, is on
    its way even while its distance to the goal does not shrink; one pressed against a wall, or standing in a
    crowd, is not. Update once per control step with the robots' positions and the seconds since the last.
    `recent`: the robots stalled now or within the last `hold` s (those that plan with the wide kernel)."""

    radius: float = 0.3
    time: float = 1.0
    distance: float = 0.5
    hold: float = 0.0
    anchor: np.ndarray | None = None  # B 2: where each robot stood when its stay began
    stay: np.ndarray | None = None  # B: s since then
    since: np.ndarray | None = None  # B: s since the robot last counted as stalled (inf: never)

    @classmethod
    def of(cls, config: MPCConfig) -> StallWatch:
        return cls(config.stall_radius, config.stall_time, config.stall_distance, config.stall_hold)

    def update(self, positions: np.ndarray, goals: np.ndarray, elapsed: float) -> np.ndarray:
        """positions, goals `(B, 2)`; returns the stalled mask `(B,)`."""
        p = np.asarray(positions, np.float64)[:, :2]
        if self.anchor is None or self.anchor.shape != p.shape:
            self.anchor, self.stay, self.since = p.copy(), np.zeros(len(p)), np.full(len(p), np.inf)
        left = np.linalg.norm(p - self.anchor, axis=-1) > self.radius
        self.anchor[left] = p[left]
        self.stay = np.where(left, 0.0, self.stay + elapsed)
        far = np.linalg.norm(p - np.asarray(goals, np.float64), axis=-1) > self.distance
        stalled = far & (self.stay >= self.time - 1e-9)  # (a sum of steps: 10 x 0.1 < 1.0)
        self.since = np.where(stalled, 0.0, self.since + elapsed)
        return stalled

    @property
    def recent(self) -> np.ndarray:
        """`(B,)`: stalled at the last update or within `hold` s before it (all False before the first update)."""
        return np.zeros(0, bool) if self.since is None else self.since <= self.hold + 1e-9

    def quiet(self, seconds: float) -> np.ndarray:
        """`(B,)`: not stalled at the last update nor within `seconds` s before it (all True before the first)."""
        return np.ones(0, bool) if self.since is None else self.since > seconds + 1e-9


class NeighbourData(NamedTuple):
    """What robot s needs from each of its K neighbours t (a stack of their belief summaries)."""

    positions: np.ndarray  # K M T+1 2: t's particle trajectories
    log_total: np.ndarray  # K M: log phi_t + sum_u log m_{u->t} at t's particles
    log_from_receiver: np.ndarray  # K M: log m_{s->t} at t's particles (as t computed it)


class Summary(NamedTuple):
    """One robot's belief summary (docs/architecture.md, "What robots exchange"), without the time stamp and ids."""

    positions: np.ndarray  # N T+1 2
    log_unary: np.ndarray  # N
    log_in: np.ndarray  # K N: one row per neighbour, in the order given to robot_step

    @property
    def log_total(self) -> np.ndarray:
        return self.log_unary + self.log_in.sum(0)


def _array(x, dtype) -> np.ndarray:
    """A C-contiguous array of `dtype` (no copy when it already is one): what the fused kernels take."""
    return np.ascontiguousarray(x, dtype=dtype)


def log_softmax(x: np.ndarray) -> np.ndarray:
    """log_softmax over the last axis: `(..., M) -> (..., M)`."""
    top = x.max(-1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    return x - top - np.log(np.exp(x - top).sum(-1, keepdims=True))


class Planner:
    """Holds the fixed parts of the problem (step model, cost schedule, obstacles) and the pure steps.

    `dtype`: the numpy dtype of the state and the kernels' specialization (float32, or float64 for tests)."""

    backend: ClassVar[str] = "numba"

    def __init__(self, config: MPCConfig, obstacles: Obstacles | None = None, dtype=np.float32):
        self.config = config
        self.dtype = np.dtype(dtype)
        model = step_model(config.dynamics, config.dt, self.dtype)
        self.state_dim = model.state_dim
        t = config.horizon
        # both models have T velocities in the cost: v_1..v_T (double integrator) or the controls (single)
        self.sch = schedule(config.costs, t, t, self.dtype)
        self.bandwidth = config.fixed_bandwidth
        self._step = (model.a, model.b)  # A, B of x' = A x + B u, on 4 states
        self._vel_is_state = model.vel_is_state
        self.set_obstacles(obstacles)
        self._belief = config.weighting == "belief"
        self._start_cache: tuple = (None, None)
        self._pairs_cache: tuple = (None, None, None)
        w = config.costs
        self._coll = Collision(
            self._belief,
            self.sch.alpha,
            float(w.collision_radius**2),
            float(w.collision_beta),
            math.cos(w.collision_swirl),
            math.sin(w.collision_swirl),
        )
        self._coll_args = as_args(self._coll)
        h = -1.0 if self.bandwidth is None else self.bandwidth  # <= 0: the kernels' median heuristic
        self._stein_args = as_args(
            SteinStep(
                h,
                np.full(1, config.bandwidth_scale),
                np.full(1, float(config.score_clip)),
                float(config.step_size),
                *config.betas,
                float(config.eps),
            )
        )

    # ------------------------------------------------------------------ state handling

    def _check_states(self, start, goal) -> tuple[np.ndarray, np.ndarray]:
        start = _array(start, self.dtype)
        goal = _array(goal, self.dtype)
        s = self.state_dim
        if start.ndim != 2 or start.shape[1] != s:
            raise GraphError(f"start states must have shape (B, {s}), got {tuple(start.shape)}")
        if goal.shape != (start.shape[0], 2):
            raise GraphError(f"goals must have shape ({start.shape[0]}, 2), got {tuple(goal.shape)}")
        if not (np.isfinite(start).all() and np.isfinite(goal).all()):
            raise GraphError("start states and goals must be finite")
        return start, goal

    def _pad_start(self, start: np.ndarray) -> np.ndarray:
        """start `(B, S)` as `(B, 4)` (the fused rollout's fixed state size); cached per array, since the start
        stays the same over the iterations of a control step."""
        if self._start_cache[0] is start:
            return self._start_cache[1]
        out = np.zeros((start.shape[0], 4), self.dtype)
        out[:, : start.shape[1]] = start
        self._start_cache = (start, out)
        return out

    def _pairs(self, mask: np.ndarray) -> tuple:
        """The robot pairs a < b of a neighbour mask as index arrays; cached per mask value (each control step
        builds a new mask, which is almost always equal to the last one)."""
        cached = self._pairs_cache[0]
        if cached is None or cached.shape != mask.shape or not np.array_equal(cached, mask):
            ia, ib = np.nonzero(np.triu(mask, 1))  # P, P
            self._pairs_cache = (mask.copy(), ia.astype(np.int64), ib.astype(np.int64))
        return self._pairs_cache[1:]

    def set_obstacles(self, obstacles: Obstacles | None) -> None:
        """Replace the obstacles of the unary cost (paper Eq. 11), e.g. to add a stopped robot; the next `shift` or
        `evaluate` uses them (the kernels take them as arrays: no recompilation)."""
        self.obstacles = (obstacles or Obstacles.make()).astype(self.dtype)
        self._unary_args = as_args(prepare_unary(self.obstacles, self.config.costs, self.sch, self.dtype))

    def evaluate(self, controls, start: np.ndarray, goal: np.ndarray):
        """Rollout and unary at the particles: `(pos (B, N, 2(T+1)), vel (B, N, 2Tv), log_phi (B, N),
        score_phi = grad_U log phi (B, N, 2T))` (one fused kernel)."""
        return rollout_unary(_array(controls, self.dtype), self._ev(start, goal))

    def init(self, start, goal, rng: np.random.Generator, neighbour_slots: int | None = None) -> PlanState:
        """Fresh particles (controls ~ N(0, init_std^2), drawn from `rng`) for B robots. `neighbour_slots`: K
        (default B)."""
        start, goal = self._check_states(start, goal)
        c = self.config
        n_robots = start.shape[0]
        u = (rng.standard_normal((n_robots, c.particles, 2 * c.horizon)) * c.init_std).astype(self.dtype)
        n_slots = n_robots if neighbour_slots is None else neighbour_slots
        pos, vel, log_phi, score = self.evaluate(u, start, goal)
        log_in = np.zeros((n_robots, n_slots, c.particles), self.dtype)
        return PlanState(u, start, goal, pos, vel, log_phi, score, log_in, None)

    def seed_controls(self, start: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """n exploratory control sequences per robot `(B, n, 2T)`: each drives at a heading ~ U[0, 2 pi) and a
        speed ~ U[0.25, 1] x max_speed, reached from the start velocity within the control limit (the double
        integrator's accelerations) or held from the first step (the single integrator's velocities)."""
        c, w = self.config, self.config.costs
        b = start.shape[0]
        heading = rng.uniform(0.0, 2.0 * math.pi, (b, n))
        speed = rng.uniform(0.25, 1.0, (b, n)) * w.max_speed
        v_goal = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]  # B n 2
        if not self._vel_is_state:  # the controls are the velocities
            return np.tile(v_goal, c.horizon).astype(self.dtype)
        v = np.broadcast_to(np.asarray(start, np.float64)[:, None, 2:4], v_goal.shape).copy()
        u = np.empty((b, n, c.horizon, 2))
        for k in range(c.horizon):  # T steps of a (B, n, 2) update
            a = (v_goal - v) / c.dt
            a *= np.minimum(1.0, w.max_control / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12))
            u[:, :, k] = a
            v += a * c.dt
        return u.reshape(b, n, -1).astype(self.dtype)

    def shift(
        self,
        state: PlanState,
        start,
        goal=None,
        steps: int = 1,
        rng: np.random.Generator | None = None,
        reseed: np.ndarray | None = None,
        wide: np.ndarray | None = None,
        clipped: np.ndarray | None = None,
    ) -> PlanState:
        """Warm start: drop the executed control(s), append `steps` fill controls, re-roll from the new start
        states (`steps=0` only re-rolls, e.g. for a new goal). With `rng`, `config.reseed` > 0 and steps > 0, the
        `config.reseed` lowest-weight particles of each robot of the mask `reseed` `(B,)` (a `StallWatch`'s) are
        replaced by `seed_controls`, their Adam moments zeroed. `wide` `(B,)` (a `StallWatch`'s `recent`): the
        robots that plan with `config.stall_bandwidth_scale` from now on, the others with
        `config.bandwidth_scale`; None keeps the state's scales. `clipped` `(B,)` (not stalled within
        `config.score_clip_hold` s: `StallWatch.quiet`): the robots whose unary score is capped at
        `config.score_clip` from now on, the others uncapped; None keeps the state's caps."""
        goal = state.goal if goal is None else goal
        start, goal = self._check_states(start, goal)
        if not (isinstance(steps, int) and 0 <= steps <= self.config.horizon):
            raise GraphError(f"steps must be an integer in [0, {self.config.horizon}], got {steps!r}")

        def sh(x: np.ndarray, last: bool) -> np.ndarray:
            if steps == 0:
                return x
            tail = np.tile(x[..., -2:], steps) if last else np.zeros_like(x[..., : 2 * steps])
            return np.concatenate([x[..., 2 * steps :], tail], -1)

        u = sh(state.controls, self.config.shift_fill == "last")
        opt = state.opt
        if opt is not None:
            opt = Adam(sh(opt.m, False), sh(opt.v, False), opt.t)
        n_new = min(self.config.reseed, self.config.particles - 1)  # the best particle always stays
        if rng is not None and reseed is not None and n_new > 0 and steps > 0:
            stuck = np.nonzero(reseed)[0]  # R: the robots re-seeded
            seeds = self.seed_controls(start, n_new, rng)  # drawn for every robot: the stream does not depend on R
            if len(stuck):
                worst = np.argsort(self.log_weights(state)[stuck], -1)[:, :n_new]  # R n: the lowest weights
                rows = stuck[:, None]
                u[rows, worst] = seeds[stuck]
                if opt is not None:
                    opt.m[rows, worst] = 0.0  # (sh made new arrays)
                    opt.v[rows, worst] = 0.0
        c = self.config
        scale, clip = state.scale, state.clip
        if wide is not None:
            scale = np.where(self._mask(wide, "wide", start), c.stall_bandwidth_scale, c.bandwidth_scale)
        if clipped is not None:
            clip = np.where(self._mask(clipped, "clipped", start), c.score_clip, 0.0)
        pos, vel, log_phi, score = self.evaluate(u, start, goal)
        return PlanState(u, start, goal, pos, vel, log_phi, score, state.log_in, opt, scale, clip)

    @staticmethod
    def _mask(mask, name: str, start: np.ndarray) -> np.ndarray:
        mask = np.asarray(mask, bool)
        if mask.shape != (start.shape[0],):
            raise GraphError(f"{name} must be a mask of shape ({start.shape[0]},), got {mask.shape}")
        return mask

    def _moving(self, state: PlanState) -> tuple:
        """What the fused Stein move changes: controls, score, Adam moments and the Adam step count of this move."""
        x = _array(state.controls, self.dtype)
        opt = state.opt
        m, v, t = (np.zeros_like(x), np.zeros_like(x), 0) if opt is None else (opt.m, opt.v, opt.t)
        score = _array(state.score_phi, self.dtype)
        return tuple(Particles(x, score, _array(m, self.dtype), _array(v, self.dtype), t + 1))

    def scales(self, state: PlanState) -> np.ndarray:
        """`(B,)` float64: each robot's factor on the median heuristic's bandwidth (`PlanState.scale`), checked
        before the kernels read it (they do not check bounds)."""
        return self._per_robot(state, "scale", self.config.bandwidth_scale, positive=True)

    def clips(self, state: PlanState) -> np.ndarray:
        """`(B,)` float64: each robot's cap on its unary score norm, 0 for none (`PlanState.clip`), checked."""
        return self._per_robot(state, "clip", self.config.score_clip, positive=False)

    @staticmethod
    def _per_robot(state: PlanState, name: str, default: float, positive: bool) -> np.ndarray:
        b = state.controls.shape[0]
        value = getattr(state, name)
        if value is None:
            return np.full(b, float(default))
        value = _array(value, np.float64)
        if value.shape != (b,) or not (np.isfinite(value) & ((value > 0) if positive else (value >= 0))).all():
            raise GraphError(f"state.{name} must be {b} finite numbers {'>' if positive else '>='} 0, got {value!r}")
        return value

    def _stein(self, state: PlanState) -> tuple:
        """The Stein move's constants for this state (a `SteinStep` as a plain tuple): its per-robot scales and
        caps."""
        if state.scale is None and state.clip is None:
            return self._stein_args
        return (self._stein_args[0], self.scales(state), self.clips(state), *self._stein_args[3:])

    def _ev(self, start: np.ndarray, goal: np.ndarray) -> tuple:
        """The evaluation constants of the fused kernels for these start states and goals (an `Evaluation`, as the
        plain tuple the entry points take)."""
        ev = Evaluation(
            *self._step, self._vel_is_state, self._pad_start(start), _array(goal, self.dtype), self._unary_args
        )
        return tuple(ev)

    def _state(self, state: PlanState, moved: Moved, log_in: np.ndarray, steps: int = 1) -> PlanState:
        """A new PlanState from the kernels' moved particles and evaluation (after `steps` Adam steps)."""
        opt = Adam(moved.m, moved.v, (0 if state.opt is None else state.opt.t) + steps)
        return PlanState(
            moved.controls,
            state.start,
            state.goal,
            moved.pos,
            moved.vel,
            moved.log_phi,
            moved.score_phi,
            log_in,
            opt,
            state.scale,
            state.clip,
        )

    def _iterated(self, state: PlanState, out: Iterated, steps: int = 1) -> tuple[PlanState, dict]:
        return self._state(state, out.moved, out.log_in, steps), {"slabs": out.slabs, "near": out.near}

    def _move(self, state: PlanState, pos_grad: np.ndarray, log_in: np.ndarray) -> PlanState:
        """Stein direction + Adam on the controls, then evaluation at the moved particles (one fused call).

        pos_grad `(B, N, T, 2)`: the gradient of the incoming log messages in the positions k = 1..T. The score
        is grad_U [log phi + sum_t log m_{t->s}] (the message part through the dynamics map); the Stein direction
        (paper Eq. 6) uses an RBF kernel on the control sequences, i.e. on what is optimized."""
        grad = _array(pos_grad, self.dtype)
        moved = move_evaluate(grad, self._moving(state), self._stein(state), self._ev(state.start, state.goal))
        return self._state(state, moved, log_in)

    @staticmethod
    def trajectories(pos: np.ndarray) -> np.ndarray:
        """`(B, N, 2(T+1))` flat positions -> `(B, N, T+1, 2)` (a view)."""
        n_robots, n_particles, _ = pos.shape
        return pos.reshape(n_robots, n_particles, -1, 2)

    # ------------------------------------------------------------------ the centralized step

    def neighbour_mask(self, state: PlanState) -> np.ndarray:
        """Robots within the communication radius of each other (start positions): `(B, B)` bool."""
        p = state.start[:, :2].astype(np.float64)  # B 2
        d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
        mask = d <= self.config.comm_radius
        np.fill_diagonal(mask, False)
        return mask

    def coefficients(self, log_total: np.ndarray, log_from_receiver: np.ndarray) -> np.ndarray:
        """c^j of sender particles in a message to a receiver (the fused kernels compute the same; the readable
        torch form is `runtime.reference.coefficients`): `(..., M), (..., M) -> (..., M)`."""
        if self._belief:
            return log_softmax(-log_from_receiver)
        return log_softmax(log_total - log_from_receiver)

    def swarm_step(self, state: PlanState, mask: np.ndarray | None = None) -> tuple[PlanState, dict]:
        """One synchronous SVBP iteration of all B robots (neighbour slots K = B, slot t = sender t)."""
        return self.swarm_steps(state, 1, mask)

    def swarm_steps(self, state: PlanState, iterations: int, mask: np.ndarray | None = None) -> tuple[PlanState, dict]:
        """`iterations` synchronous SVBP iterations of all B robots in one fused call (the same as calling
        `swarm_step` that often; info sums slabs and near)."""
        self._check_swarm(state, iterations)
        n_robots, n_particles, _ = state.controls.shape
        mask = self.neighbour_mask(state) if mask is None else np.asarray(mask, dtype=bool)
        ia, ib = self._pairs(mask)  # P, P: a < b
        if ia.shape[0] == 0:
            no_grad = np.zeros((n_robots, n_particles, self.config.horizon, 2), self.dtype)
            for _ in range(iterations):
                state = self._move(state, no_grad, state.log_in)
            return state, {"slabs": 0, "near": 0}
        # one fused call: per iteration the coefficients and both message directions of every pair, the Stein
        # move and the evaluation
        out = swarm_iterations(
            iterations,
            _array(self.trajectories(state.pos), self.dtype),
            _array(state.log_phi, self.dtype),
            _array(state.log_in, self.dtype),
            ia,
            ib,
            self._coll_args,
            self._moving(state),
            self._stein(state),
            self._ev(state.start, state.goal),
        )
        return self._iterated(state, out, steps=iterations)

    @staticmethod
    def _check_swarm(state: PlanState, iterations: int) -> None:
        n_robots = state.controls.shape[0]
        if state.log_in.shape[1] != n_robots:
            raise GraphError(f"swarm state needs {n_robots} neighbour slots, got {state.log_in.shape[1]}")
        if not (isinstance(iterations, int) and iterations >= 1):
            raise GraphError(f"iterations must be an integer >= 1, got {iterations!r}")

    # ------------------------------------------------------------------ the per-robot (decentralized) step

    def robot_step(self, state: PlanState, neighbours: NeighbourData) -> tuple[PlanState, dict]:
        """One SVBP iteration of ONE robot (state with B = 1) given its K neighbours' summaries.

        Computes the messages into this robot only; the new `state.log_in` is `(1, K, N)` in the neighbours'
        order, which is what this robot publishes (see `summary`).
        """
        if state.controls.shape[0] != 1:
            raise GraphError(f"robot_step takes one robot's state (B = 1), got B = {state.controls.shape[0]}")
        n_neighbours = neighbours.positions.shape[0]
        n_particles = state.controls.shape[1]
        if n_neighbours == 0:
            no_grad = np.zeros((1, n_particles, self.config.horizon, 2), self.dtype)
            moved = self._move(state, no_grad, np.zeros((1, 0, n_particles), self.dtype))
            return moved, {"slabs": 0, "near": 0}
        self.check_neighbours(neighbours)
        a = lambda x: _array(x, self.dtype)  # noqa: E731
        # one fused call: coefficients (with the divide-out) and the messages into this robot, move, evaluation
        out = robot_iteration(
            a(self.trajectories(state.pos)),
            a(neighbours.positions),
            a(neighbours.log_total),
            a(neighbours.log_from_receiver),
            self._coll_args,
            self._moving(state),
            self._stein(state),
            self._ev(state.start, state.goal),
        )
        return self._iterated(state, out)

    def check_neighbours(self, nb: NeighbourData) -> None:
        check_neighbours(nb, self.config.horizon)

    def summary(self, state: PlanState, robot: int = 0) -> Summary:
        """The belief summary of robot `robot` of a state (what it publishes after an iteration)."""
        n = state.controls.shape[1]
        return Summary(state.pos[robot].reshape(n, -1, 2), state.log_phi[robot], state.log_in[robot])

    @staticmethod
    def neighbour_data(state: PlanState, receiver: int, senders: list[int]) -> NeighbourData:
        """Neighbour summaries for `receiver` taken from a swarm state (slot t = robot t): what the decentralized
        robot would receive from each sender."""
        idx = np.asarray(senders, dtype=np.int64).reshape(-1)
        n = state.controls.shape[1]
        total = state.log_phi + state.log_in.sum(1)  # B N
        t1 = state.pos.shape[2] // 2  # T+1 (explicit: -1 is ambiguous for no senders)
        return NeighbourData(state.pos[idx].reshape(len(idx), n, t1, 2), total[idx], state.log_in[idx, receiver])

    # ------------------------------------------------------------------ estimates

    @staticmethod
    def log_weights(state: PlanState) -> np.ndarray:
        """log w = log phi + sum_t log m_{t->s} (unnormalized): `(B, N)`."""
        return state.log_phi + state.log_in.sum(1)

    def best(self, state: PlanState) -> np.ndarray:
        """Index of the highest-weight particle of each robot: `(B,)`."""
        return self.log_weights(state).argmax(-1)

    def best_control(self, state: PlanState) -> np.ndarray:
        """First control of each robot's highest-weight particle: `(B, 2)`."""
        i = self.best(state)
        return state.controls[np.arange(i.shape[0]), i, :2]

    def best_trajectory(self, state: PlanState) -> np.ndarray:
        """Positions of each robot's highest-weight particle: `(B, T+1, 2)`."""
        i = self.best(state)
        b = i.shape[0]
        return state.pos[np.arange(b), i].reshape(b, -1, 2)

    def estimate_weights(self, state: PlanState) -> np.ndarray:
        """The weights `(B, N)` (rows sum to 1) of the particles in the executed estimate (`config.estimate`).

        "best": one-hot at the highest-weight particle i*. "mode_mean": w_j k(x_j, x_i*) normalized, with w the
        particle weights (phi times the incoming messages) and k an RBF kernel on the position trajectories whose
        bandwidth is `estimate_bandwidth` times the median squared distance to x_i*: the local weighted mean of
        the best mode: a particle of another mode (the other side of an obstacle or robot) gets at most
        exp(-2 / estimate_bandwidth) of a near particle's kernel weight when the modes split the particles evenly
        (the median is then half the squared distance between them), far less when the best mode holds most."""
        log_w = self.log_weights(state).astype(np.float64)  # B N
        b, n = log_w.shape
        i = log_w.argmax(-1)
        if self.config.estimate == "best":
            out = np.zeros((b, n))
            out[np.arange(b), i] = 1.0
            return out
        pos = state.pos.astype(np.float64)  # B N 2(T+1)
        d2 = ((pos - pos[np.arange(b), i][:, None]) ** 2).sum(-1)  # B N
        h = np.maximum(np.median(d2, -1, keepdims=True) * self.config.estimate_bandwidth, 1e-12)
        logit = log_w - d2 / h
        w = np.exp(logit - logit.max(-1, keepdims=True))
        return w / w.sum(-1, keepdims=True)

    def control(self, state: PlanState) -> np.ndarray:
        """The first control to execute `(B, 2)`: of the estimate `config.estimate` (a mean of first controls is
        the first control of the mean trajectory: the rollout is linear in the controls)."""
        w = self.estimate_weights(state)
        return np.einsum("bn,bnd->bd", w, state.controls[..., :2].astype(np.float64)).astype(state.controls.dtype)

    def trajectory(self, state: PlanState) -> np.ndarray:
        """The estimate's position trajectory `(B, T+1, 2)` (what a robot tracks)."""
        w = self.estimate_weights(state)
        b = w.shape[0]
        mean = np.einsum("bn,bnd->bd", w, state.pos.astype(np.float64))
        return mean.reshape(b, -1, 2).astype(state.pos.dtype)


def check_neighbours(nb: NeighbourData, horizon: int) -> None:
    """Neighbour summaries have the shapes `robot_step` needs and finite positions (both backends check this)."""
    t = horizon
    positions = np.asarray(nb.positions)
    k = positions.shape[0]
    if positions.ndim != 4 or positions.shape[2:] != (t + 1, 2):
        raise GraphError(f"neighbour positions must have shape (K, M, {t + 1}, 2), got {tuple(positions.shape)}")
    m = positions.shape[1]
    for name in ("log_total", "log_from_receiver"):
        v = getattr(nb, name)
        if tuple(v.shape) != (k, m):
            raise GraphError(f"neighbour {name} must have shape ({k}, {m}), got {tuple(v.shape)}")
    if not (np.isfinite(positions).all() and not np.isnan(np.asarray(nb.log_total)).any()):
        raise GraphError("neighbour positions must be finite and log_total must not be NaN")


def make_planner(config: MPCConfig, obstacles: Obstacles | None = None, backend: str = "numba", dtype=np.float32):
    """The planner of a backend: "numba" (`Planner`, the fused kernels: the fast path, and no torch) or "torch"
    (`runtime.mpc_torch.TorchPlanner`: plain torch with autograd, readable, the same interface and results to
    float rounding). Both take and return numpy arrays at their interface; the state is the backend's own."""
    if backend == "numba":
        return Planner(config, obstacles, dtype)
    if backend == "torch":
        from runtime.mpc_torch import TorchPlanner

        return TorchPlanner(config, obstacles, dtype)
    raise GraphError(f"planner backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


class SVBPMPC:
    """Centralized SVBP-MPC for simulation: `reset(starts, goals)`, then `control = mpc(states)` each step."""

    def __init__(self, config: MPCConfig, obstacles: Obstacles | None = None, seed: int = 0, backend: str = "numba"):
        if backend == "numba":
            warm_up()  # compile or load the kernels now, so that the first control step's time is the planning's
        self.planner = make_planner(config, obstacles, backend)
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.state: PlanState | None = None
        self.last_info: dict = {}
        self.stall = StallWatch.of(config)

    def reset(self, starts, goals) -> None:
        self.state = self.planner.init(starts, goals, self.rng)
        self.stall = StallWatch.of(self.config)
        self._first = True

    def __call__(self, states) -> np.ndarray:
        if self.state is None:
            raise GraphError("call reset(starts, goals) before planning")
        p = self.planner
        states = np.asarray(states)
        steps = 0 if self._first else 1
        stalled = self.stall.update(states[:, :2], self.state.goal, steps * self.config.dt)
        clipped = self.stall.quiet(self.config.score_clip_hold)
        state = p.shift(
            self.state, states, steps=steps, rng=self.rng, reseed=stalled, wide=self.stall.recent, clipped=clipped
        )
        iters = self.config.iterations + (self.config.init_iterations if self._first else 0)
        self._first = False
        if iters:
            state, info = p.swarm_steps(state, iters, p.neighbour_mask(state))
        else:
            info = {"slabs": 0}
        self.state = state
        self.last_info = {"slabs": info["slabs"]}
        return p.control(state)


_WARM: set[np.dtype] = set()


def warm_up(dtype=np.float32) -> float:
    """Compile (first run after an install or an edit, ~30 s) or load from numba's on-disk cache (well under a
    second) every fused planning kernel the planner runs, for `dtype`, by one tiny centralized and one
    decentralized step. Returns the seconds it took; a no-op after the first call per process and dtype. Call it
    before timing or before a control loop with deadlines starts."""
    dtype = np.dtype(dtype)
    if dtype in _WARM:
        return 0.0
    t0 = time.perf_counter()
    planner = Planner(
        MPCConfig(particles=4, horizon=3, dynamics="single", dt=0.25), Obstacles.make([((0.5, 0.5), (0.2, 0.2))]), dtype
    )
    state = planner.init([[0.0, 0.0], [0.3, 0.0]], np.ones((2, 2)), np.random.default_rng(0))
    state, _ = planner.swarm_step(state)
    one = PlanState(*(x[:1] for x in state[:7]), state.log_in[:1, 1:], None)
    planner.robot_step(one, planner.neighbour_data(state, 0, [1]))
    planner.robot_step(one, planner.neighbour_data(state, 0, []))  # no neighbours: the separate move kernels
    _WARM.add(dtype)
    return time.perf_counter() - t0
