"""GaBP baseline (paper section VI-B): Gaussian BP with one node per robot = its control sequence.

Factors have the form E(tau) = 1/2 (h(tau) - b)^T Sigma^-1 (h(tau) - b):
- the quadratic goal / velocity / control costs with h = [states from the rollout, tau] (linear in tau through
  the dynamics, so exact: a constant information matrix per control step);
- one bound factor per robot with h = the hinges (|v_k| - max_speed)_+ and (|u_k| - max_control)_+ of the cost's
  soft speed and control bounds (2T residuals, weight 2 x bound_weight, so that E is the cost's bound term);
- one obstacle factor per robot with h = the obstacle cost at each time step (T residuals), b = 0;
- one collision factor per robot pair within the communication radius (5 m) with h = the collision cost
  alpha_k (1 - (d_k / r)^beta)_+ at each time step, b = 0.
The nonlinear factors are linearized about the current means every iteration (first-order Taylor through the
dynamics), messages are the usual Gaussian marginalizations in information form, 50 iterations per control step,
and beliefs are re-initialized every step (mean 0.7 randn, covariance 0.7 I). The robot executes the first control
of its mean. Float64, batched over robots and pairs.
"""

from __future__ import annotations

import numpy as np
import torch

from experiments.planning.scenes import Scene
from runtime.costs import CostWeights, Obstacles, signed_distance
from runtime.dynamics import DoubleIntegrator


class GaBPController:
    name = "gabp"

    def __init__(
        self,
        iterations: int = 50,
        comm_radius: float = 5.0,
        init_std: float = 0.7,
        init_cov: float = 0.7,
        sigma_obstacle: float = 1.0,
        sigma_collision: float = 1.0,
        damping: float = 0.5,
        costs: CostWeights | None = None,
    ):
        self.iterations = iterations
        self.comm_radius = comm_radius
        self.init_std = init_std
        self.init_cov = init_cov
        self.sig_o = sigma_obstacle
        self.sig_c = sigma_collision
        self.damping = damping
        self.w = costs or CostWeights()

    def reset(self, scene: Scene, starts: np.ndarray, goals: np.ndarray, seed: int) -> None:
        torch.set_num_threads(1)
        self.gen = torch.Generator().manual_seed(seed)
        t = scene.horizon
        self.t = t
        self.dyn = DoubleIntegrator(scene.dt)
        m = self.dyn.maps(t, torch.float64)
        self.maps = m
        w = self.w
        wg = torch.full((t + 1,), w.goal_running, dtype=torch.float64)
        wg[0] = 0.0
        wg[t] = w.goal_terminal
        self.wg = (2 * wg).repeat_interleave(2)  # 2(T+1)
        self.wv = torch.full((2 * t,), 2 * w.velocity, dtype=torch.float64)
        self.wu = torch.full((2 * t,), 2 * w.control, dtype=torch.float64)
        # quadratic part: Lambda_q = PU W_g PU^T + VU W_v VU^T + W_u (controls as row vectors)
        self.lam_q = (m.pu * self.wg) @ m.pu.T + (m.vu * self.wv) @ m.vu.T + torch.diag(self.wu)  # 2T 2T
        self.goals = torch.as_tensor(goals, dtype=torch.float64)
        self.obs = Obstacles.from_specs(scene.obstacles, np.float64)
        self.w_obs = torch.linspace(*w.obstacle_weight, t, dtype=torch.float64)
        self.alpha = torch.linspace(*w.collision_alpha, t, dtype=torch.float64)
        self.pu1 = m.pu[:, 2:].reshape(2 * t, t, 2)  # 2T T 2: d p_k / d U for k = 1..T
        self.vu1 = m.vu.reshape(2 * t, -1, 2)  # 2T Tv 2: d v_k / d U
        self.uu1 = torch.eye(2 * t, dtype=torch.float64).reshape(2 * t, t, 2)  # 2T T 2: d u_k / d U
        self.mean = None

    def _rollout(self, u: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        return (x0 @ self.maps.p0 + u @ self.maps.pu).view(u.shape[0], -1, 2)  # R T+1 2

    def _obstacle_jac(self, pos: torch.Tensor):
        """Per-step obstacle cost h (R, T) and its Jacobian in the controls (R, T, 2T)."""
        p = pos[:, 1:, :].detach().requires_grad_(True)  # R T 2
        if len(self.obs) == 0:
            return p.new_zeros(p.shape[:2]), p.new_zeros(*p.shape[:2], 2 * self.t)
        pen = (self.w.obstacle_margin - signed_distance(p, self.obs)).clamp_min(0.0)  # R T O
        h = self.w_obs * pen.pow(self.w.obstacle_power).sum(-1)  # R T
        (g,) = torch.autograd.grad(h.sum(), p)  # R T 2: step k's cost depends on p_k only
        jac = torch.einsum("rkc,ukc->rku", g, self.pu1)  # R T 2T
        return h.detach(), jac

    def _bound_jac(self, mu: torch.Tensor, x0: torch.Tensor):
        """The bound residuals h (R, 2T): (|v_k| - max_speed)_+ for the T velocities, then (|u_k| - max_control)_+
        for the T controls, and their Jacobian in the controls (R, 2T, 2T); zero rows where a bound holds."""
        r, t = mu.shape[0], self.t
        vel = (x0 @ self.maps.v0 + mu @ self.maps.vu).view(r, -1, 2)  # R Tv 2
        u = mu.view(r, t, 2)  # R T 2
        hs, js = [], []
        for x, lim, dx in ((vel, self.w.max_speed, self.vu1), (u, self.w.max_control, self.uu1)):
            n = x.norm(dim=-1).clamp_min(1e-12)  # R K
            over = n > lim
            hs.append(torch.where(over, n - lim, 0.0))
            unit = torch.where(over[..., None], x / n[..., None], 0.0)  # R K 2: d|x_k| / d x_k where active
            js.append(torch.einsum("rkc,ukc->rku", unit, dx))  # R K 2T
        return torch.cat(hs, -1), torch.cat(js, -2)

    def act(self, states: np.ndarray) -> np.ndarray:
        x0 = torch.as_tensor(states, dtype=torch.float64)  # R 4
        r, t = x0.shape[0], self.t
        d2t = 2 * t
        m = self.maps
        # eta_q = PU W_g (goal - base_p) + VU W_v (0 - base_v)
        gt = self.goals.repeat(1, t + 1)  # R 2(T+1)
        eta_q = ((gt - x0 @ m.p0) * self.wg) @ m.pu.T - ((x0 @ m.v0) * self.wv) @ m.vu.T  # R 2T
        eye = torch.eye(d2t, dtype=torch.float64)
        pos0 = x0[:, :2]
        near = torch.cdist(pos0, pos0) <= self.comm_radius
        pairs = torch.triu(near, 1).nonzero()  # P 2
        ia, ib = pairs[:, 0], pairs[:, 1]
        npair = pairs.shape[0]
        # re-initialized beliefs
        mu = self.init_std * torch.randn((r, d2t), generator=self.gen, dtype=torch.float64)
        lam_b = (eye / self.init_cov).expand(r, d2t, d2t).clone()
        eta_b = torch.einsum("rij,rj->ri", lam_b, mu)
        # factor -> variable messages, [a side, b side]
        msg_lam = torch.zeros(2, npair, d2t, d2t, dtype=torch.float64)
        msg_eta = torch.zeros(2, npair, d2t, dtype=torch.float64)
        for _ in range(self.iterations):
            pos = self._rollout(mu, x0)  # R T+1 2
            h_o, j_o = self._obstacle_jac(pos)
            s_o = 1.0 / self.sig_o**2
            lam_o = s_o * j_o.transpose(1, 2) @ j_o  # R 2T 2T
            eta_o = s_o * torch.einsum("rku,rk->ru", j_o, torch.einsum("rku,ru->rk", j_o, mu) - h_o)
            h_b, j_b = self._bound_jac(mu, x0)
            s_b = 2 * self.w.bound_weight
            lam_o = lam_o + s_b * j_b.transpose(1, 2) @ j_b
            eta_o = eta_o + s_b * torch.einsum("rku,rk->ru", j_b, torch.einsum("rku,ru->rk", j_b, mu) - h_b)
            lam_u = self.lam_q + lam_o
            eta_u = eta_q + eta_o
            if npair:
                # collision residuals per step h_k = alpha_k (1 - (d/r)^beta)_+ ; dh/dp_a = -dh/dp_b
                dp = pos[ia, 1:] - pos[ib, 1:]  # P T 2
                d = dp.norm(dim=-1).clamp_min(1e-6)  # P T
                rad = self.w.collision_radius
                inside = d < rad
                ratio = (d / rad).clamp_max(1.0)
                h = torch.where(inside, self.alpha * (1 - ratio.pow(self.w.collision_beta)), 0.0)  # P T
                g = torch.where(
                    inside, -self.alpha * self.w.collision_beta * ratio.pow(self.w.collision_beta) / d**2, 0.0
                )
                ja = torch.einsum("pkc,ukc->pku", g[..., None] * dp, self.pu1)  # P T 2T; J_b = -J_a
                s_c = 1.0 / self.sig_c**2
                jj = s_c * ja.transpose(1, 2) @ ja  # P 2T 2T: blocks [[jj, -jj], [-jj, jj]]
                resid = torch.einsum("pku,pu->pk", ja, mu[ia] - mu[ib]) - h  # P T
                e_a = s_c * torch.einsum("pku,pk->pu", ja, resid)  # P 2T; e_b = -e_a
                new_lam, new_eta = [], []
                for side, (_me, other, sign) in enumerate(((ia, ib, 1.0), (ib, ia, -1.0))):
                    # message from the other variable into the factor: its belief without this factor
                    o = 1 - side
                    lam_in = lam_b[other] - msg_lam[o]
                    eta_in = eta_b[other] - msg_eta[o]
                    a = jj + lam_in  # P 2T 2T: the other's block
                    sol = torch.linalg.solve(a, torch.cat([-jj, (-sign * e_a + eta_in)[..., None]], -1))
                    # marginalize: Lambda_me - Lambda_mo A^-1 Lambda_om with Lambda_mo = -jj
                    new_lam.append(jj + jj @ sol[..., :d2t])
                    new_eta.append(sign * e_a + (jj @ sol[..., d2t:]).squeeze(-1))
                dmp = self.damping
                msg_lam = dmp * msg_lam + (1 - dmp) * torch.stack(new_lam)
                msg_eta = dmp * msg_eta + (1 - dmp) * torch.stack(new_eta)
                lam_b = lam_u.clone().index_add_(0, ia, msg_lam[0]).index_add_(0, ib, msg_lam[1])
                eta_b = eta_u.clone().index_add_(0, ia, msg_eta[0]).index_add_(0, ib, msg_eta[1])
            else:
                lam_b, eta_b = lam_u, eta_u
            mu = torch.linalg.solve(lam_b, eta_b[..., None]).squeeze(-1)  # R 2T
        self.mean = mu
        self._x0 = x0
        return mu[:, :2].numpy()

    def plan(self) -> np.ndarray:
        return self._rollout(self.mean, self._x0).numpy()
