"""SVBP-MPC in plain torch: the readable backend of the planner, with autograd in place of hand-written gradients.

`TorchPlanner` has the interface and the state of `runtime.mpc.Planner` (numpy arrays in, numpy arrays out, the
same `PlanState`), and computes every step with the differentiable torch forms of `runtime.reference`:

1. rollout `Dynamics.rollout` of the controls `(B, N, T, 2)` -> states `(B, N, T+1, S)`;
2. log phi = -`unary_cost` (paper Eq. 11) and its score grad_U log phi by autograd;
3. messages into each robot (paper Eq. 4, log space) through the collision factor `collision_log_psi` (paper
   Eq. 12): log m_{t->s}(x_s^i) = logsumexp_j [c_t^j + log psi(x_t^j, x_s^i)], with the coefficients
   `reference.coefficients`, evaluated for all particle pairs at once `(K, M, N)` (no culling), and their gradient
   in s's controls by autograd through the rollout (t's particles are constants to s);
4. the unary score capped per particle (`clip_norm`, `MPCConfig.score_clip`), the Stein direction
   `svgd_direction` (paper Eq. 6, RBF kernel on the control sequences, median heuristic) and an Adam step
   `ascent_step`.

Because the state is the same, one state can be stepped by either backend: the tests step the same state with
both and compare (to float rounding: the fused kernels floor distances at 1e-6 r and sum in another order).
The numba backend is the fast path (decentralized iteration ~1 ms here); this one is for reading, for changing the
costs with autograd doing the gradients, and for checking the kernels. Importing it imports torch.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch

from runtime.costs import collision_log_psi, obstacle_cost, turn, unary_cost
from runtime.dynamics import make_dynamics
from runtime.mpc import Adam, MPCConfig, NeighbourData, Planner, PlanState
from runtime.optim import AdamState, ascent_step
from runtime.problem import Obstacles
from runtime.reference import coefficients, svgd_direction


def clip_norm(score: torch.Tensor, cap: torch.Tensor) -> torch.Tensor:
    """Each particle's score `(B, N, D)` scaled down to norm `cap[b]` `(B,)` where it is longer (cap 0: as it is):
    `MPCConfig.score_clip`."""
    norm = score.norm(dim=-1, keepdim=True)  # B N 1
    cap = cap[:, None, None]
    factor = torch.where((cap > 0) & (norm > cap), cap / norm.clamp_min(torch.finfo(score.dtype).tiny), 1.0)
    return score * factor


class TorchPlanner(Planner):
    """`runtime.mpc.Planner` with its arithmetic in torch (autograd); state handling is shared with it."""

    backend: ClassVar[str] = "torch"

    def __init__(self, config: MPCConfig, obstacles: Obstacles | None = None, dtype=np.float32):
        super().__init__(config, obstacles, dtype)
        self.tdtype = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}[self.dtype]
        self.dyn = make_dynamics(config.dynamics, config.dt)

    def _t(self, x) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=self.dtype))

    @staticmethod
    def _np(x: torch.Tensor) -> np.ndarray:
        return x.detach().contiguous().numpy()

    # ------------------------------------------------------------------ rollout and unary

    def _rollout(self, u: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """u `(B, N, 2T)`, start `(B, S)` -> positions `(B, N, T+1, 2)`, velocities the costs see `(B, N, T, 2)`."""
        b, n, _ = u.shape
        uu = u.view(b, n, -1, 2)
        x = self.dyn.rollout(start[:, None, :].expand(b, n, -1), uu)  # B N T+1 S
        vel = x[..., 1:, 2:4] if self.state_dim == 4 else uu  # double: v_1..v_T; single: the controls
        return x[..., :2], vel

    def _evaluate(self, u: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> tuple:
        u = u.detach().requires_grad_(True)
        pos, vel = self._rollout(u, start)
        b, n, _ = u.shape
        w = self.config.costs
        log_phi = -unary_cost(pos, vel, u.view(b, n, -1, 2), goal[:, None, :], self.obstacles, w)
        if w.obstacle_swirl and len(self.obstacles):  # the obstacle part's gradient in the positions turned
            (score,) = torch.autograd.grad(log_phi.sum(), u, retain_graph=True)
            (g,) = torch.autograd.grad(-obstacle_cost(pos, self.obstacles, w).sum(), pos, retain_graph=True)
            (extra,) = torch.autograd.grad(pos, u, grad_outputs=turn(g, w.obstacle_swirl) - g)
            score = score + extra
        else:
            (score,) = torch.autograd.grad(log_phi.sum(), u)
        return tuple(self._np(x) for x in (pos.reshape(b, n, -1), vel.reshape(b, n, -1), log_phi, score))

    def evaluate(self, controls, start, goal):
        return self._evaluate(self._t(controls), self._t(start), self._t(goal))

    # ------------------------------------------------------------------ messages

    def _log_psi(self, pa: torch.Tensor, pb: torch.Tensor) -> torch.Tensor:
        """log psi between every particle of a and of b: `(..., Na, T+1, 2), (..., Nb, T+1, 2) -> (..., Na, Nb)`
        (the start k = 0 is shared by a robot's particles and skipped)."""
        return collision_log_psi(pa[..., :, None, 1:, :], pb[..., None, :, 1:, :], self.config.costs)

    def _counts(self, pa: torch.Tensor, pb: torch.Tensor) -> dict:
        """What the fused kernels report: slabs, the (pair, k) whose particle bounding boxes come within r, and
        near, the (pair, k, particle pair) within r. pa `(P, Na, T+1, 2)`, pb `(P, Nb, T+1, 2)`."""
        r = self.config.costs.collision_radius
        lo_a, hi_a = pa[:, :, 1:].amin(1), pa[:, :, 1:].amax(1)  # P T 2
        lo_b, hi_b = pb[:, :, 1:].amin(1), pb[:, :, 1:].amax(1)
        gap = torch.maximum(torch.maximum(lo_b - hi_a, lo_a - hi_b), torch.zeros(()))  # P T 2
        d = (pa[:, :, None, 1:] - pb[:, None, :, 1:]).norm(dim=-1)  # P Na Nb T
        return {"slabs": int((gap.square().sum(-1) < r * r).sum()), "near": int((d < r).sum())}

    def _robot_messages(self, u, start, nb: NeighbourData) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """log m_{t->s} at s's particles `(1, K, N)` and their gradient in s's controls `(1, N, 2T)`."""
        u = u.detach().requires_grad_(True)
        pos, _ = self._rollout(u, start)  # 1 N T+1 2
        nb_pos = self._t(nb.positions)  # K M T+1 2
        c = coefficients(self._t(nb.log_total), self._t(nb.log_from_receiver), self.config.weighting)  # K M
        lp = self._log_psi(nb_pos, pos)  # K M N
        log_m = torch.logsumexp(c[:, :, None] + lp, 1)  # K N
        grad = self._through_rollout(log_m.sum(), pos, u)
        counts = self._counts(nb_pos, pos.detach().expand(nb_pos.shape[0], -1, -1, -1))
        return log_m.detach()[None], grad, counts

    def _through_rollout(self, log_m: torch.Tensor, pos: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """d log_m / d u: the gradient in the positions `(..., N, T+1, 2)`, each 2-vector turned counter-clockwise
        by the swirl angle (`CostWeights.collision_swirl`), then carried back through the rollout to u."""
        (g,) = torch.autograd.grad(log_m, pos, retain_graph=True)
        if self.config.costs.collision_swirl:
            g = turn(g, self.config.costs.collision_swirl)
        (grad,) = torch.autograd.grad(pos, u, grad_outputs=g)
        return grad

    def _swarm_messages(self, u, start, log_phi, log_in, ia, ib) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """All messages of a centralized iteration for the robot pairs (ia < ib): the new log_in `(B, B, N)` and
        the gradient of each robot's incoming log messages in its own controls `(B, N, 2T)`."""
        u = u.detach().requires_grad_(True)
        pos, _ = self._rollout(u, start)  # B N T+1 2
        total = log_phi + log_in.sum(1)  # B N
        w = self.config.weighting
        c_ab = coefficients(total[ia], log_in[ia, ib], w)  # P N: a's particles in a -> b
        c_ba = coefficients(total[ib], log_in[ib, ia], w)  # P N
        # each message is differentiated in its receiver's positions only: the sender's are constants
        into_b = torch.logsumexp(c_ab[:, :, None] + self._log_psi(pos[ia].detach(), pos[ib]), 1)  # P N_b
        into_a = torch.logsumexp(c_ba[:, None, :] + self._log_psi(pos[ia], pos[ib].detach()), 2)  # P N_a
        grad = self._through_rollout(into_b.sum() + into_a.sum(), pos, u)
        new_in = torch.zeros_like(log_in)
        new_in[ib, ia] = into_b.detach()
        new_in[ia, ib] = into_a.detach()
        return new_in, grad, self._counts(pos[ia].detach(), pos[ib].detach())

    # ------------------------------------------------------------------ the Stein move

    def _stein_move(self, state: PlanState, msg_grad: torch.Tensor, log_in: np.ndarray) -> PlanState:
        """Score = grad_U log phi + the messages' gradient, Stein direction (paper Eq. 6), one Adam step, and the
        evaluation at the moved particles."""
        c = self.config
        x = self._t(state.controls)
        score = clip_norm(self._t(state.score_phi), self._t(self.clips(state))) + msg_grad
        direction, _ = svgd_direction(x, score, c.fixed_bandwidth, self.scales(state))
        opt = None if state.opt is None else AdamState([self._t(state.opt.m)], [self._t(state.opt.v)], state.opt.t)
        (new,), opt = ascent_step([x], [direction], opt, "adam", c.step_size, c.betas, c.eps)
        pos, vel, log_phi, score_phi = self._evaluate(new, self._t(state.start), self._t(state.goal))
        adam = Adam(self._np(opt.m[0]), self._np(opt.v[0]), opt.t)
        return PlanState(
            self._np(new), state.start, state.goal, pos, vel, log_phi, score_phi, log_in, adam, state.scale, state.clip
        )

    def _move(self, state: PlanState, pos_grad, log_in) -> PlanState:
        """A move without messages (`pos_grad` is zero here: the no-neighbour case)."""
        return self._stein_move(state, torch.zeros_like(self._t(state.controls)), log_in)

    # ------------------------------------------------------------------ the steps

    def swarm_steps(self, state: PlanState, iterations: int, mask=None) -> tuple[PlanState, dict]:
        self._check_swarm(state, iterations)
        mask = self.neighbour_mask(state) if mask is None else np.asarray(mask, dtype=bool)
        ia, ib = self._pairs(mask)
        if ia.shape[0] == 0:
            return super().swarm_steps(state, iterations, mask)  # the move-only loop
        info = {"slabs": 0, "near": 0}
        ia_t, ib_t = torch.from_numpy(ia), torch.from_numpy(ib)
        for _ in range(iterations):
            new_in, grad, counts = self._swarm_messages(
                self._t(state.controls), self._t(state.start), self._t(state.log_phi), self._t(state.log_in), ia_t, ib_t
            )
            state = self._stein_move(state, grad, self._np(new_in))
            info = {k: info[k] + counts[k] for k in info}
        return state, info

    def robot_step(self, state: PlanState, neighbours: NeighbourData) -> tuple[PlanState, dict]:
        if state.controls.shape[0] != 1 or neighbours.positions.shape[0] == 0:
            return super().robot_step(state, neighbours)  # the checks, and the move without messages
        self.check_neighbours(neighbours)
        log_in, grad, counts = self._robot_messages(self._t(state.controls), self._t(state.start), neighbours)
        return self._stein_move(state, grad, self._np(log_in)), counts
