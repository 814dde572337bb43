"""Independent references shared by the tests (not collected: no test_ prefix).

Written from the textbook equations in matrix form, without trajdiffuser.dynamics or the
optimizer's own check, so that an error there cannot hide itself. The one exception is
`discretize_numpy` at the end: the former vectorized discretization, built on the (separately
tested) trajdiffuser.dynamics, kept as the regression reference of the compiled kernel.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

# the mirror across the lateral axis 3, as a diagonal map on the 17 rows of z:
# r3, v3 -> -; q = (q0, q1, q2, q3) -> (q0, -q1, -q2, q3); omega -> (-w1, -w2, w3); T3 -> -T3
MIRROR_ROWS = np.array([1, 1, -1, 1, 1, -1, 1, -1, -1, 1, -1, -1, 1, 1, 1, 1, -1], dtype=float)


def mirror_problem(p):
    r, v, q, w, vf = p.r0, p.v0, p.q0, p.omega0, p.v_f
    return p.replace(r0=(r[0], r[1], -r[2]), v0=(v[0], v[1], -v[2]), q0=(q[0], -q[1], -q[2], q[3]),
                     omega0=(-w[0], -w[1], w[2]), v_f=(vf[0], vf[1], -vf[2]))


def dcm_IB(q: np.ndarray) -> np.ndarray:
    """C_{I<-B}(q) = (q0^2 - |qv|^2) I + 2 qv qv^T + 2 q0 [qv]x."""
    q0, qv = q[0], q[1:]
    S = np.array([[0, -qv[2], qv[1]], [qv[2], 0, -qv[0]], [-qv[1], qv[0], 0]])
    return (q0 * q0 - qv @ qv) * np.eye(3) + 2 * np.outer(qv, qv) + 2 * q0 * S


def rhs_tau(p):
    """dx/dtau = sigma f(x, u(tau)) on one interval of length dtau with linear (FOH) controls."""
    g = np.array(p.g)
    r_T = np.array(p.r_T_B)
    J = np.array(p.J_B)
    J_inv = np.linalg.inv(J)

    def rhs(s, x, u0, u1, dtau, sigma):
        lam = s / dtau
        T = (1 - lam) * u0 + lam * u1
        v, q, w, m = x[3:6], x[6:10], x[10:13], x[13]
        dq = 0.5 * np.array([-q[1:] @ w, *(q[0] * w + np.cross(q[1:], w))])
        dw = J_inv @ (np.cross(r_T, T) - np.cross(w, J @ w))
        dx = np.concatenate([v, dcm_IB(q) @ T / m + g, dq, dw, [-p.alpha_m * np.linalg.norm(T)]])
        return sigma * dx

    return rhs


def propagate_foh(p, z: np.ndarray, t_f: float) -> np.ndarray:
    """Node states (14 x K) from p's initial state under the FOH controls of z."""
    K = z.shape[1]
    rhs = rhs_tau(p)
    dtau = 1.0 / (K - 1)
    x = p.x0.astype(float)
    out = np.empty((14, K))
    out[:, 0] = x
    for k in range(K - 1):
        sol = solve_ivp(rhs, (0.0, dtau), x, method="DOP853", rtol=1e-10, atol=1e-12,
                        args=(z[14:17, k], z[14:17, k + 1], dtau, t_f))
        x = sol.y[:, -1]
        out[:, k + 1] = x
    return out


def angle_of_attack_deg(z: np.ndarray) -> np.ndarray:
    """Angle between -v and the body thrust axis at every node [deg]."""
    out = []
    for k in range(z.shape[1]):
        v = z[3:6, k]
        a = dcm_IB(z[6:10, k]) @ np.array([1.0, 0.0, 0.0])
        s = np.linalg.norm(v)
        out.append(0.0 if s == 0 else math.degrees(math.acos(np.clip(-(a @ v) / (s * np.linalg.norm(a)), -1, 1))))
    return np.array(out)


# ---------------------------------------------------------------------------------------
# the former numpy discretization (all intervals batched, RK4 on x and [Phi, P_B, P_C, P_S])
# ---------------------------------------------------------------------------------------

def discretize_numpy(X: np.ndarray, U: np.ndarray, sigma: float, veh, substeps: int = 6) -> dict:
    """A, B, C, S, z, x_end of the first-order-hold discretization, as trajdiffuser computed
    them before the compiled kernel (same algorithm, numpy over a batch of intervals)."""
    from trajdiffuser.dynamics import jacobians

    n_x = 14
    n = X.shape[1] - 1
    dtau = 1.0 / n
    h = dtau / substeps
    u0, u1 = U[:, :-1].T, U[:, 1:].T
    x = X[:, :-1].T.copy()
    M = np.zeros((n, n_x, n_x + 7))
    M[:, :, :n_x] = np.eye(n_x)

    def rhs(s, x, M):
        lp = s / dtau
        fx, A, B = jacobians(x, (1.0 - lp) * u0 + lp * u1, veh)
        dM = sigma * (A @ M)
        dM[:, :, n_x:n_x + 3] += sigma * (1.0 - lp) * B
        dM[:, :, n_x + 3:n_x + 6] += sigma * lp * B
        dM[:, :, -1] += fx
        return sigma * fx, dM

    s = 0.0
    for _ in range(substeps):
        k1x, k1M = rhs(s, x, M)
        k2x, k2M = rhs(s + h / 2, x + h / 2 * k1x, M + h / 2 * k1M)
        k3x, k3M = rhs(s + h / 2, x + h / 2 * k2x, M + h / 2 * k2M)
        k4x, k4M = rhs(s + h, x + h * k3x, M + h * k3M)
        x = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        M = M + h / 6 * (k1M + 2 * k2M + 2 * k3M + k4M)
        s += h

    A, B, C, S = M[:, :, :n_x], M[:, :, n_x:n_x + 3], M[:, :, n_x + 3:n_x + 6], M[:, :, -1]
    z = (x - np.einsum("nij,nj->ni", A, X[:, :-1].T) - np.einsum("nij,nj->ni", B, u0)
         - np.einsum("nij,nj->ni", C, u1) - S * sigma)
    return {"A": A, "B": B, "C": C, "S": S, "z": z, "x_end": x}


def propagate_numpy(X: np.ndarray, U: np.ndarray, sigma: float, veh, substeps: int = 6) -> np.ndarray:
    """The former numpy propagate_intervals: each node alone to the end of its interval."""
    from trajdiffuser.dynamics import f

    n = X.shape[1] - 1
    dtau = 1.0 / n
    h = dtau / substeps
    u0, u1 = U[:, :-1].T, U[:, 1:].T
    x = X[:, :-1].T.copy()

    def rhs(s, x):
        lp = s / dtau
        return sigma * f(x, (1.0 - lp) * u0 + lp * u1, veh)

    s = 0.0
    for _ in range(substeps):
        k1 = rhs(s, x)
        k2 = rhs(s + h / 2, x + h / 2 * k1)
        k3 = rhs(s + h / 2, x + h / 2 * k2)
        k4 = rhs(s + h, x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        s += h
    return x
