"""The 6-DoF equations of motion in torch, for a dynamics-consistency constraint energy.

The same model as trajdiffuser.dynamics (paper Eq. dynamics2) and the same interval
propagation as the optimizer's check and the sample metrics (optimizer/discretize.py): each
node state is propagated alone over its interval by RK4 under first-order-hold thrust, with the
trajectory's own t_f. Batched over samples and intervals, differentiable, so that

    d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f)       (N, 14, K-1)

can be a constraint |d_k| <= tol of ConstraintEnergy: the dynamics added at sampling time.
"""

from __future__ import annotations

import torch

from ..layout import N_STATE

DEFAULT_SUBSTEPS = 4  # RK4 steps per interval (the metrics use optimizer/discretize's default)


class Dynamics6DoF:
    """dx/dt for states x (N, 14, M) and body thrust u (N, 3, M), M trajectories' intervals."""

    def __init__(self, problem) -> None:
        self.g = torch.tensor(problem.g, dtype=torch.float64)
        self.alpha_m = float(problem.alpha_m)
        self.r_T = torch.tensor(problem.r_T_B, dtype=torch.float64)
        self.J = torch.tensor(problem.J_B, dtype=torch.float64)
        self.J_inv = torch.linalg.inv(self.J)

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        v, q, w, m = x[:, 3:6], x[:, 6:10], x[:, 10:13], x[:, 13:14]
        g, r_T, J, J_inv = (a.to(x) for a in (self.g, self.r_T, self.J, self.J_inv))
        thrust_inertial = _rotate_body_to_inertial(q, u)
        dv = thrust_inertial / m + g[None, :, None]
        dq = 0.5 * _omega_times_q(w, q)
        Jw = torch.einsum("ij,njm->nim", J, w)
        torque = torch.cross(r_T[None, :, None].expand_as(u), u, dim=1) - torch.cross(w, Jw, dim=1)
        dw = torch.einsum("ij,njm->nim", J_inv, torque)
        dm = -self.alpha_m * torch.linalg.vector_norm(u, dim=1, keepdim=True)
        return torch.cat([v, dv, dq, dw, dm], dim=1)


def _rotate_body_to_inertial(q: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """C_{I<-B}(q) u in the homogeneous form of dynamics.dcm_inertial_from_body."""
    q0, q1, q2, q3 = q.unbind(dim=1)
    u1, u2, u3 = u.unbind(dim=1)
    return torch.stack([
        (q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3) * u1 + 2 * (q1 * q2 - q0 * q3) * u2 + 2 * (q1 * q3 + q0 * q2) * u3,
        2 * (q1 * q2 + q0 * q3) * u1 + (q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3) * u2 + 2 * (q2 * q3 - q0 * q1) * u3,
        2 * (q1 * q3 - q0 * q2) * u1 + 2 * (q2 * q3 + q0 * q1) * u2 + (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) * u3,
    ], dim=1)


def _omega_times_q(w: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Omega(omega) q (dynamics.omega_matrix)."""
    w1, w2, w3 = w.unbind(dim=1)
    q0, q1, q2, q3 = q.unbind(dim=1)
    return torch.stack([-w1 * q1 - w2 * q2 - w3 * q3,
                        w1 * q0 + w3 * q2 - w2 * q3,
                        w2 * q0 - w3 * q1 + w1 * q3,
                        w3 * q0 + w2 * q1 - w1 * q2], dim=1)


def interval_defects(z: torch.Tensor, t_f: torch.Tensor, f: Dynamics6DoF,
                     substeps: int = DEFAULT_SUBSTEPS) -> torch.Tensor:
    """d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f) for z (N, 17, K), t_f (N,): (N, 14, K-1)."""
    x, u = z[:, :N_STATE], z[:, N_STATE:]
    K = z.shape[2]
    h = (t_f / ((K - 1) * substeps))[:, None, None]  # RK4 step, physical time
    u0, u1 = u[:, :, :-1], u[:, :, 1:]
    s = x[:, :, :-1]
    for i in range(substeps):
        a, b = i / substeps, (i + 1) / substeps
        ua, um, ub = ((1 - c) * u0 + c * u1 for c in (a, 0.5 * (a + b), b))
        k1 = f(s, ua)
        k2 = f(s + 0.5 * h * k1, um)
        k3 = f(s + 0.5 * h * k2, um)
        k4 = f(s + h * k3, ub)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x[:, :, 1:] - s


def dynamics_defect(problem, tol: float = 0.0, substeps: int = DEFAULT_SUBSTEPS):
    """The dynamics as a constraint fn(z, t_f) -> |d_k| - tol, (N, 14 (K-1)): <= 0 where every
    interval follows the equations of motion to tol (physical units). Samples with t_f <= 0
    cannot be propagated; their intervals use |t_f| (the energy still pulls their states)."""
    from .constraints import Inequality

    f = Dynamics6DoF(problem)

    def g(z: torch.Tensor, t_f: torch.Tensor) -> torch.Tensor:
        return interval_defects(z, t_f.abs(), f, substeps).abs() - tol
    return Inequality(g, "dynamics")
