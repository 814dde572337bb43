"""6-DoF rigid-body equations of motion (paper Eq. dynamics2) with analytic Jacobians.

State x = (r, v, q, omega, m) in the layout's order, control u = T_B (body-frame thrust).
Everything is vectorized over a leading batch axis: x (N, 14), u (N, 3).

    dr/dt     = v
    dv/dt     = C_{I<-B}(q) T / m + g
    dq/dt     = 1/2 Omega(omega) q          (= 1/2 q (x) (0, omega), Hamilton product)
    domega/dt = J^-1 (r_T x T - omega x J omega)
    dm/dt     = -alpha_m |T|
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .layout import M, N_CONTROL, N_STATE, OMEGA, Q, R, V

_EPS_THRUST = 1e-9  # |T| floor in d|T|/dT (T_min > 0 keeps real iterates away from 0)


@dataclass(frozen=True)
class Vehicle:
    """Constants of the equations of motion, taken from a Problem."""

    g: np.ndarray  # (3,) gravity, inertial
    alpha_m: float  # fuel consumption rate
    r_T: np.ndarray  # (3,) thrust point, body
    J: np.ndarray  # (3, 3) inertia, body
    J_inv: np.ndarray  # (3, 3)

    @classmethod
    def from_problem(cls, problem) -> "Vehicle":
        J = np.array(problem.J_B, dtype=float)
        return cls(g=np.array(problem.g, float), alpha_m=problem.alpha_m,
                   r_T=np.array(problem.r_T_B, float), J=J, J_inv=np.linalg.inv(J))


# ---------------------------------------------------------------------------------------
# quaternion helpers (scalar first, Hamilton product)
# ---------------------------------------------------------------------------------------

def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q, batched over leading axes."""
    p0, pv = p[..., :1], p[..., 1:]
    q0, qv = q[..., :1], q[..., 1:]
    scalar = p0 * q0 - np.sum(pv * qv, axis=-1, keepdims=True)
    vector = p0 * qv + q0 * pv + cross(pv, qv)
    return np.concatenate([scalar, vector], axis=-1)


def dcm_inertial_from_body(q: np.ndarray) -> np.ndarray:
    """C_{I<-B}(q) (..., 3, 3): maps body vectors to inertial. Its transpose is C_{B<-I}.

    Written in the homogeneous (quadratic) form, exact for |q| = 1, so that f and its
    analytic Jacobian agree also for the slightly non-unit quaternions of SCvx iterates.
    """
    q0, q1, q2, q3 = (q[..., i] for i in range(4))
    C = np.empty(q.shape[:-1] + (3, 3))
    C[..., 0, 0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    C[..., 0, 1] = 2 * (q1 * q2 - q0 * q3)
    C[..., 0, 2] = 2 * (q1 * q3 + q0 * q2)
    C[..., 1, 0] = 2 * (q1 * q2 + q0 * q3)
    C[..., 1, 1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    C[..., 1, 2] = 2 * (q2 * q3 - q0 * q1)
    C[..., 2, 0] = 2 * (q1 * q3 - q0 * q2)
    C[..., 2, 1] = 2 * (q2 * q3 + q0 * q1)
    C[..., 2, 2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    return C


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross is several times slower on small batches)."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], axis=-1)


def skew(a: np.ndarray) -> np.ndarray:
    """[a]x (..., 3, 3) such that [a]x b = a x b."""
    S = np.zeros(a.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -a[..., 2], a[..., 1]
    S[..., 1, 0], S[..., 1, 2] = a[..., 2], -a[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -a[..., 1], a[..., 0]
    return S


def omega_matrix(w: np.ndarray) -> np.ndarray:
    """Omega(omega) (..., 4, 4) with dq/dt = 1/2 Omega(omega) q."""
    w1, w2, w3 = w[..., 0], w[..., 1], w[..., 2]
    O = np.zeros(w.shape[:-1] + (4, 4))
    O[..., 0, 1], O[..., 0, 2], O[..., 0, 3] = -w1, -w2, -w3
    O[..., 1, 0], O[..., 1, 2], O[..., 1, 3] = w1, w3, -w2
    O[..., 2, 0], O[..., 2, 1], O[..., 2, 3] = w2, -w3, w1
    O[..., 3, 0], O[..., 3, 1], O[..., 3, 2] = w3, w2, -w1
    return O


# ---------------------------------------------------------------------------------------
# equations of motion
# ---------------------------------------------------------------------------------------

def f(x: np.ndarray, u: np.ndarray, veh: Vehicle) -> np.ndarray:
    """dx/dt (N, 14)."""
    q, w, m = x[:, Q], x[:, OMEGA], x[:, M]
    C = dcm_inertial_from_body(q)
    dx = np.empty_like(x)
    dx[:, R] = x[:, V]
    dx[:, V] = np.einsum("nij,nj->ni", C, u) / m + veh.g
    dx[:, Q] = 0.5 * np.einsum("nij,nj->ni", omega_matrix(w), q)
    Jw = w @ veh.J.T
    dx[:, OMEGA] = (cross(np.broadcast_to(veh.r_T, u.shape), u) - cross(w, Jw)) @ veh.J_inv.T
    dx[:, M] = -veh.alpha_m * np.linalg.norm(u, axis=1, keepdims=True)
    return dx


def jacobians(x: np.ndarray, u: np.ndarray, veh: Vehicle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f(x, u), df/dx (N, 14, 14) and df/du (N, 14, 3), analytic."""
    n = x.shape[0]
    q, w, m = x[:, Q], x[:, OMEGA], x[:, M]
    q0, qv = q[:, 0:1], q[:, 1:4]
    C = dcm_inertial_from_body(q)
    CT = np.einsum("nij,nj->ni", C, u)  # C_{I<-B} T
    Om = omega_matrix(w)
    Jw = w @ veh.J.T
    T_norm = np.maximum(np.linalg.norm(u, axis=1, keepdims=True), _EPS_THRUST)

    fx = np.empty_like(x)
    fx[:, R] = x[:, V]
    fx[:, V] = CT / m + veh.g
    fx[:, Q] = 0.5 * np.einsum("nij,nj->ni", Om, q)
    fx[:, OMEGA] = (cross(np.broadcast_to(veh.r_T, u.shape), u) - cross(w, Jw)) @ veh.J_inv.T
    fx[:, M] = -veh.alpha_m * T_norm

    A = np.zeros((n, N_STATE, N_STATE))
    A[:, 0:3, 3:6] = np.eye(3)
    # d(C(q) T)/dq for C(q) T = (q0^2 - |qv|^2) T + 2 (qv.T) qv + 2 q0 qv x T
    qT = np.sum(qv * u, axis=1)[:, None, None]
    dq0 = 2.0 * (q0 * u + cross(qv, u))
    dqv = 2.0 * (qT * np.eye(3) + qv[:, :, None] * u[:, None, :] - u[:, :, None] * qv[:, None, :]
                 - q0[:, :, None] * skew(u))
    inv_m = (1.0 / m)[:, :, None]
    A[:, 3:6, 6:7] = dq0[:, :, None] * inv_m
    A[:, 3:6, 7:10] = dqv * inv_m
    A[:, 3:6, 13] = -CT / (m * m)
    A[:, 6:10, 6:10] = 0.5 * Om
    A[:, 6, 10:13] = -0.5 * qv
    A[:, 7:10, 10:13] = 0.5 * (q0[:, :, None] * np.eye(3) + skew(qv))
    A[:, 10:13, 10:13] = veh.J_inv @ (skew(Jw) - skew(w) @ veh.J)

    B = np.zeros((n, N_STATE, N_CONTROL))
    B[:, 3:6, :] = C * inv_m
    B[:, 10:13, :] = veh.J_inv @ skew(veh.r_T)
    B[:, 13, :] = -veh.alpha_m * u / T_norm
    return fx, A, B


# ---------------------------------------------------------------------------------------
# The paper's 3-DoF model with drag under PD control (Sec. "Including Drag using
# Compositional Diffusion"): an easy-to-sample, lower-fidelity model whose diffusion model
# is composed with TrajDiffuser by product.
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DragPD:
    """Parameters of the 3-DoF drag model; all others as the paper's Table algorithm_settings."""

    C_d: float = 0.1  # drag coefficient [-]: drag acceleration = -C_d |v| v
    K_p: float = 5.0  # proportional gain [1/s^2]
    K_d: float = 2.0  # derivative gain [1/s]
    t_f: float = 3.0  # horizon [-] (the paper's t_f guess)
    K: int = 20  # nodes
    g: tuple[float, float, float] = (-1.0, 0.0, 0.0)  # gravity [-], first axis up
    v_target: tuple[float, float, float] = (-0.1, 0.0, 0.0)  # the landing velocity v_f
    r_target: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the landing site

    def __post_init__(self) -> None:
        for name in ("C_d", "K_p", "K_d"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.t_f > 0:
            raise ValueError(f"t_f must be > 0, got {self.t_f}")
        if self.K < 2:
            raise ValueError(f"K must be >= 2, got {self.K}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


def simulate_drag_pd(r0: np.ndarray, v0: np.ndarray, params: DragPD = DragPD()
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trajectories of the 3-DoF drag model from r0, v0 (N, 3): r, v, T, each (N, 3, K).

    Semi-implicit Euler on the K nodes, dt = t_f / (K - 1) (the paper's equations, with the
    time step on every acceleration, which the paper's printed velocity update omits):

        T_k     = K_p (r_target - r_k) + K_d (v_target - v_k)          the command at node k
        v_{k+1} = v_k + dt (g + T_k - C_d |v_k| v_k)
        r_{k+1} = r_k + dt v_{k+1}

    T is an inertial acceleration command (the model has no attitude and no mass); T at the
    last node is the command there, not applied. Vectorized over N.
    """
    r0, v0 = np.atleast_2d(np.asarray(r0, float)), np.atleast_2d(np.asarray(v0, float))
    if r0.shape != v0.shape or r0.shape[1] != 3:
        raise ValueError(f"r0 and v0 must both be (N, 3), got {r0.shape} and {v0.shape}")
    n, K = r0.shape[0], params.K
    dt = params.t_f / (K - 1)
    g, r_t, v_t = (np.asarray(a, float) for a in (params.g, params.r_target, params.v_target))
    r, v, T = (np.empty((n, 3, K)) for _ in range(3))
    r[:, :, 0], v[:, :, 0] = r0, v0
    for k in range(K):
        T[:, :, k] = params.K_p * (r_t - r[:, :, k]) + params.K_d * (v_t - v[:, :, k])
        if k + 1 < K:
            speed = np.linalg.norm(v[:, :, k], axis=1, keepdims=True)
            v[:, :, k + 1] = v[:, :, k] + dt * (g + T[:, :, k] - params.C_d * speed * v[:, :, k])
            r[:, :, k + 1] = r[:, :, k] + dt * v[:, :, k + 1]
    return r, v, T
