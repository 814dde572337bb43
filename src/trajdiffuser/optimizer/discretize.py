"""First-order-hold discretization with time dilation (Szmuk & Acikmese 2018, Sec. III).

Normalized time tau in [0, 1], dx/dtau = sigma f(x, u) with sigma = t_f. Controls are linear
between nodes: u(tau) = lam_minus(tau) u_k + lam_plus(tau) u_{k+1}. Linearizing about the
reference gives, per interval k,

    x_{k+1} = A_k x_k + B_k u_k + C_k u_{k+1} + S_k sigma + z_k

All K-1 intervals are integrated at once (a batch axis) with fixed-step RK4. Instead of the
inverse-STM formulation we integrate the sensitivities directly,

    Phi' = A Phi,   P_B' = A P_B + B lam_minus,   P_C' = A P_C + B lam_plus,   P_S' = A P_S + f,

and obtain z_k from the propagated end state: z_k = x_end - A_k x_k - B_k u_k - C_k u_{k+1} - S_k sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dynamics import Vehicle, f, jacobians
from ..layout import N_CONTROL, N_STATE

DEFAULT_SUBSTEPS = 6  # RK4 steps per interval; see tests/test_discretize.py for the accuracy check


@dataclass(frozen=True)
class Discretization:
    A: np.ndarray  # (K-1, 14, 14)
    B: np.ndarray  # (K-1, 14, 3)
    C: np.ndarray  # (K-1, 14, 3)
    S: np.ndarray  # (K-1, 14)
    z: np.ndarray  # (K-1, 14)
    x_end: np.ndarray  # (K-1, 14): x_k propagated to the end of its interval
    defect: np.ndarray  # (K-1, 14): x_end - x_{k+1}, the nonlinear dynamics error of the reference


_N_SENS = N_STATE + 2 * N_CONTROL + 1  # columns of [Phi, P_B, P_C, P_S]


def discretize(X: np.ndarray, U: np.ndarray, sigma: float, veh: Vehicle,
               substeps: int = DEFAULT_SUBSTEPS) -> Discretization:
    """Linearize and discretize about the reference X (14 x K), U (3 x K), sigma."""
    K = X.shape[1]
    n = K - 1
    dtau = 1.0 / n
    h = dtau / substeps
    u0, u1 = U[:, :-1].T, U[:, 1:].T  # (n, 3)
    x = X[:, :-1].T.copy()
    M = np.zeros((n, N_STATE, _N_SENS))
    M[:, :, :N_STATE] = np.eye(N_STATE)

    def rhs(s: float, x: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lp = s / dtau  # lam_plus
        u = (1.0 - lp) * u0 + lp * u1
        fx, A, B = jacobians(x, u, veh)
        dM = sigma * (A @ M)
        dM[:, :, N_STATE:N_STATE + 3] += sigma * (1.0 - lp) * B
        dM[:, :, N_STATE + 3:N_STATE + 6] += sigma * lp * B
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

    A_d = M[:, :, :N_STATE]
    B_d = M[:, :, N_STATE:N_STATE + 3]
    C_d = M[:, :, N_STATE + 3:N_STATE + 6]
    S_d = M[:, :, -1]
    z_d = (x - np.einsum("nij,nj->ni", A_d, X[:, :-1].T) - np.einsum("nij,nj->ni", B_d, u0)
           - np.einsum("nij,nj->ni", C_d, u1) - S_d * sigma)
    return Discretization(A=A_d, B=B_d, C=C_d, S=S_d, z=z_d, x_end=x, defect=x - X[:, 1:].T)


def propagate_intervals(X: np.ndarray, U: np.ndarray, sigma: float, veh: Vehicle,
                        substeps: int = DEFAULT_SUBSTEPS) -> np.ndarray:
    """Each node state propagated alone to the end of its interval (K-1, 14); no sensitivities."""
    K = X.shape[1]
    n = K - 1
    dtau = 1.0 / n
    h = dtau / substeps
    u0, u1 = U[:, :-1].T, U[:, 1:].T
    x = X[:, :-1].T.copy()

    def rhs(s: float, x: np.ndarray) -> np.ndarray:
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
