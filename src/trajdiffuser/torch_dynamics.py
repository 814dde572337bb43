"""The 6-DoF equations of motion in torch: differentiable, batched, for losses and energies.

The same model as trajdiffuser.dynamics (paper Eq. dynamics2) and the same interval
propagation as the optimizer's check and the sample metrics (optimizer/discretize.py): a node
state is propagated over its interval by RK4 under first-order-hold thrust, with the
trajectory's own t_f. Batched over samples and intervals, so that

    d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f)       (N, 14, K-1)

is a training loss (diffusion/distill.py's DefectLoss) or a constraint |d_k| <= tol of a
composed energy (compose/dynamics.py); and a trajectory's states can be the chain of F from
node 0 (`rollout`: the representation that draws the thrust and simulates the states,
diffusion/representation.py).
"""

from __future__ import annotations

import torch

from .layout import M, N_STATE

DEFAULT_SUBSTEPS = 4  # RK4 steps per interval (the metrics use optimizer/discretize's default)


class Dynamics6DoF:
    """dx/dt for states x (N, 14, M) and body thrust u (N, 3, M), M trajectories' intervals."""

    def __init__(self, problem) -> None:
        self.g = torch.tensor(problem.g, dtype=torch.float64)
        self.alpha_m = float(problem.alpha_m)
        self.r_T = torch.tensor(problem.r_T_B, dtype=torch.float64)
        self.J = torch.tensor(problem.J_B, dtype=torch.float64)
        self.J_inv = torch.linalg.inv(self.J)

    # the constants as one float64 vector (g, alpha_m, r_T, J row-major: 16), e.g. in a weights file
    def constants(self) -> torch.Tensor:
        return torch.cat([self.g, torch.tensor([self.alpha_m], dtype=torch.float64), self.r_T, self.J.reshape(-1)])

    @classmethod
    def from_constants(cls, c) -> "Dynamics6DoF":
        from types import SimpleNamespace

        c = [float(v) for v in torch.as_tensor(c, dtype=torch.float64).reshape(-1)]
        if len(c) != 16:
            raise ValueError(f"the vehicle constants are 16 numbers (g, alpha_m, r_T, J), got {len(c)}")
        return cls(SimpleNamespace(g=c[0:3], alpha_m=c[3], r_T_B=c[4:7], J_B=[c[7:10], c[10:13], c[13:16]]))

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


def propagate(s: torch.Tensor, u0: torch.Tensor, u1: torch.Tensor, dt: torch.Tensor, f: Dynamics6DoF,
              substeps: int = DEFAULT_SUBSTEPS) -> torch.Tensor:
    """F(x_k, u_k, u_{k+1}): states s (N, 14, M) over intervals of length dt (N, 1, 1) under
    thrust linear from u0 to u1 (N, 3, M), by `substeps` RK4 steps."""
    h = dt / substeps
    for i in range(substeps):
        a, b = i / substeps, (i + 1) / substeps
        ua, um, ub = ((1 - c) * u0 + c * u1 for c in (a, 0.5 * (a + b), b))
        k1 = f(s, ua)
        k2 = f(s + 0.5 * h * k1, um)
        k3 = f(s + 0.5 * h * k2, um)
        k4 = f(s + h * k3, ub)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def interval_defects(z: torch.Tensor, t_f: torch.Tensor, f: Dynamics6DoF,
                     substeps: int = DEFAULT_SUBSTEPS) -> torch.Tensor:
    """d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f) for z (N, 17, K), t_f (N,): (N, 14, K-1)."""
    x, u = z[:, :N_STATE], z[:, N_STATE:]
    dt = (t_f / (z.shape[2] - 1))[:, None, None]
    return x[:, :, 1:] - propagate(x[:, :, :-1], u[:, :, :-1], u[:, :, 1:], dt, f, substeps)


def rollout(z: torch.Tensor, t_f: torch.Tensor, f: Dynamics6DoF, substeps: int = DEFAULT_SUBSTEPS) -> torch.Tensor:
    """z (N, 17, K) whose state rows after node 0 hold residuals d_k (interval_defects) ->
    the trajectory x_{k+1} = F(x_k, u_k, u_{k+1}) + d_k, except node K-1's r, v, q and omega,
    which z holds as they are (the final conditions): what the chain misses of them is the last
    interval's defect. The inverse of `residuals`; differentiable.

    The chain is sequential, 4 x substeps evaluations of f per interval: in torch that is
    ~10,000 tiny operations (0.35 s a batch on this CPU, `rollout_reference`), so it runs in the
    compiled kernels of the optimizer's discretization, and its gradient is the adjoint of their
    sensitivities (the Jacobians of each interval's RK4 map, exact for an explicit Runge-Kutta
    method): 0.5 ms for one trajectory, ~85 ms forward and backward for 256."""
    return _Rollout.apply(z, t_f, f, substeps)


def rollout_reference(z: torch.Tensor, t_f: torch.Tensor, f: Dynamics6DoF,
                      substeps: int = DEFAULT_SUBSTEPS) -> torch.Tensor:
    """`rollout` written in torch operations (autograd's own gradient; the tests' reference)."""
    x, u = z[:, :N_STATE], z[:, N_STATE:]
    K = z.shape[2]
    dt = (t_f / (K - 1))[:, None, None]
    nodes = [x[:, :, :1]]
    for k in range(K - 1):
        nodes.append(propagate(nodes[-1], u[:, :, k:k + 1], u[:, :, k + 1:k + 2], dt, f, substeps) + x[:, :, k + 1:k + 2])
    final = torch.cat([x[:, :M.start, -1:], nodes[-1][:, M, :]], dim=1)  # r, v, q, omega given; m simulated
    return torch.cat([torch.cat(nodes[:-1] + [final], dim=2), u], dim=1)


def _kernel_vehicle(f: Dynamics6DoF):
    """The constants as the compiled kernels take them (dynamics.Vehicle)."""
    from .dynamics import Vehicle

    return Vehicle(g=f.g.numpy(), alpha_m=f.alpha_m, r_T=f.r_T.numpy(), J=f.J.numpy(), J_inv=f.J_inv.numpy())


class _Rollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, z, t_f, f, substeps):
        import numpy as np

        from .optimizer.discretize import rollout_states

        veh = _kernel_vehicle(f)
        zn, tn = z.detach().cpu().double().numpy(), t_f.detach().cpu().double().numpy()
        states = np.stack([rollout_states(zi[:N_STATE], zi[N_STATE:], ti, veh, substeps) for zi, ti in zip(zn, tn)])
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            # the interval maps' Jacobians about the chain: [Phi, P_B, P_C, P_S] (N, K-1, 14, 21)
            ctx.sens = np.stack([_sensitivities(xi, zi[N_STATE:], ti, veh, substeps)
                                 for xi, zi, ti in zip(states, zn, tn)])
        out = torch.cat([torch.as_tensor(states), torch.as_tensor(zn[:, N_STATE:])], dim=1)
        return out.to(dtype=z.dtype, device=z.device)

    @staticmethod
    def backward(ctx, grad):
        import numpy as np

        from .optimizer.columns import COL_B, COL_C, COL_S

        # in numpy: the adjoint chain is ~20 tiny products in sequence, where torch's per-call
        # overhead was most of the time (a composed draw of the STC reads its estimate through this)
        sens = ctx.sens  # (N, K-1, 14, 21) float64
        G = grad.detach().cpu().double().numpy()
        K = G.shape[2]
        gz = np.zeros_like(G)
        gz[:, N_STATE:] = G[:, N_STATE:]  # the thrust passes through
        gz[:, :M.start, K - 1] = G[:, :M.start, K - 1]  # so do the final r, v, q, omega
        lams = np.zeros((G.shape[0], K - 1, N_STATE))  # lam_k: the adjoint of x_{k+1} = F_k(x_k, u_k, u_k+1, t_f) + d_k
        lam = np.zeros_like(G[:, :N_STATE, 0])
        lam[:, M] = G[:, M, K - 1]  # the chain's last node: its mass only
        for k in range(K - 2, -1, -1):
            lams[:, k] = lam
            lam = G[:, :N_STATE, k] + np.einsum("nij,ni->nj", sens[:, k, :, :N_STATE], lam)
        gz[:, :N_STATE, 1:] += lams.transpose(0, 2, 1)  # d_k
        gz[:, :N_STATE, 0] = lam
        gz[:, N_STATE:, :-1] += np.einsum("nkij,nki->njk", sens[:, :, :, COL_B:COL_B + 3], lams)
        gz[:, N_STATE:, 1:] += np.einsum("nkij,nki->njk", sens[:, :, :, COL_C:COL_C + 3], lams)
        g_tf = np.einsum("nki,nki->n", sens[:, :, :, COL_S], lams)
        return torch.as_tensor(gz).to(grad), torch.as_tensor(g_tf).to(grad), None, None


def _sensitivities(states, U, t_f, veh, substeps):
    """[Phi, P_B, P_C, P_S] (K-1, 14, 21) of each interval about the trajectory `states` (14 x K)."""
    import numpy as np

    from .optimizer.discretize import discretize

    d = discretize(states, U, t_f, veh, substeps)
    return np.concatenate([d.A, d.B, d.C, d.S[:, :, None]], axis=2)


def residuals(z: torch.Tensor, t_f: torch.Tensor, f: Dynamics6DoF, substeps: int = DEFAULT_SUBSTEPS) -> torch.Tensor:
    """z (N, 17, K) -> the same with the state rows after node 0 replaced by the residuals
    d_k = x_{k+1} - F(x_k, u_k, u_{k+1}), except node K-1's r, v, q, omega (`rollout`)."""
    d = interval_defects(z, t_f, f, substeps)
    final = torch.cat([z[:, :M.start, -1:], d[:, M, -1:]], dim=1)
    states = torch.cat([z[:, :N_STATE, :1], d[:, :, :-1], final], dim=2)
    return torch.cat([states, z[:, N_STATE:]], dim=1)
