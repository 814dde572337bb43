"""Gauss-Newton projection of a trajectory onto the nonlinear dynamics.

A model sample follows the equations of motion only approximately (docs/journal.md, "Sample
quality"). This finds a nearby trajectory whose intervals follow them:

    min |y - y_sample|_W^-1   s.t.   d(y) = x_end(x_k, u_k, u_{k+1}; t_f) - x_{k+1} = 0,   k < K-1,

over the entries of the 17 x K matrix that the boundary conditions do not fix, plus t_f, with
d the first-order-hold interval propagation of the optimizer's discretization. Each iteration
is the minimum-norm Gauss-Newton step of that underdetermined system,

    y <- y - W J^T (J W J^T)^-1 d(y),

with J from the same discretization SCvx linearizes with (A_k, B_k, C_k, S_k), so a step is one
discretization and one 14 (K-1)-square solve. W holds squared scales: the model's scaler
(its RobustScaler units), so a step moves each entry in proportion to its spread in the data.
A step that does not lower the defect is halved, up to MAX_HALVINGS times; then it stops.
Constraints (thrust bounds, gimbal, tilt) are not enforced: that is SCvx's job.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solveh_banded

from .dynamics import Vehicle
from .layout import N_ROWS, N_STATE
from .optimizer.discretize import discretize
from .problem import Problem

MAX_HALVINGS = 4
RELATIVE_DAMPING = 1e-9


@dataclass(frozen=True)
class Projection:
    z: np.ndarray  # (17, K)
    t_f: float
    defects: list[float]  # summed |defect| before each iteration and at the end


def fixed_entries(K: int) -> np.ndarray:
    """(17, K) bool: the entries the boundary conditions fix (the model's inpainting mask)."""
    from .diffusion.representation import boundary_mask

    return boundary_mask(K)[:N_ROWS]


def project_onto_dynamics(problem: Problem, z: np.ndarray, t_f: float, iterations: int = 3,
                          scale: np.ndarray | None = None, t_f_scale: float = 1.0) -> Projection:
    """Up to `iterations` Gauss-Newton steps from (z, t_f) toward d = 0; `scale` (17, K) and
    `t_f_scale` weight the entries (None: all 1)."""
    K = z.shape[1]
    veh = Vehicle.from_problem(problem)
    weights = np.ones((N_ROWS, K)) if scale is None else np.asarray(scale, float)[:N_ROWS] ** 2
    weights = np.where(fixed_entries(K), 0.0, weights)  # the boundary values do not move
    z, t_f = np.array(z, dtype=float), float(t_f)
    if not (np.isfinite(t_f) and t_f > 0 and np.all(np.isfinite(z))):  # nothing to propagate
        return Projection(z, t_f, [np.inf])
    disc = discretize(z[:N_STATE], z[N_STATE:], t_f, veh)
    defects = [_size(disc.defect)]
    for _ in range(iterations):
        dz, dt = _gauss_newton_step(disc, weights, t_f_scale ** 2)
        for _halving in range(MAX_HALVINGS + 1):
            z_new, t_new = z - dz, t_f - dt
            disc_new = discretize(z_new[:N_STATE], z_new[N_STATE:], t_new, veh) if t_new > 0 else None
            if disc_new is not None and _size(disc_new.defect) < defects[-1]:
                break
            dz, dt = 0.5 * dz, 0.5 * dt
        else:
            break
        z, t_f, disc = z_new, t_new, disc_new
        defects.append(_size(disc.defect))
    return Projection(z, t_f, defects)


def _size(defect: np.ndarray) -> float:
    value = float(np.abs(defect).sum())
    return value if np.isfinite(value) else np.inf


def _gauss_newton_step(disc, weights: np.ndarray, t_f_weight: float) -> tuple[np.ndarray, float]:
    """W J^T (J W J^T)^-1 d for d = x_end - x_{k+1}: the step of z (17, K) and of t_f.

    Interval k's 14 equations touch node k through P_k = [A_k B_k], node k+1 through
    Q_k = [-I C_k] and t_f through S_k. With W diagonal per node (zero on the fixed entries),
    J W J^T = T + w S S^T: T is block-tridiagonal (banded, half-bandwidth 27) and the t_f term
    has rank one, so the solve is a banded Cholesky plus Sherman-Morrison; no 266 x 312
    Jacobian is formed."""
    n = disc.A.shape[0]
    P = np.concatenate([disc.A, disc.B], axis=2)  # (n, 14, 17)
    Q = np.concatenate([np.broadcast_to(-np.eye(N_STATE), disc.A.shape), disc.C], axis=2)
    W = weights.T  # (K, 17)
    PW, QW = P * W[:-1, None, :], Q * W[1:, None, :]
    T = np.zeros((n, N_STATE, n, N_STATE))
    k = np.arange(n)
    T[k, :, k, :] = PW @ P.transpose(0, 2, 1) + QW @ Q.transpose(0, 2, 1)
    T[k[:-1], :, k[1:], :] = QW[:-1] @ P[1:].transpose(0, 2, 1)
    T = T.reshape(n * N_STATE, n * N_STATE)
    # J is rank-deficient by design: the roll rate cannot be torqued (r_T is on the roll axis)
    # and |q| is conserved, so some of the 14 (K-1) equations are redundant given the fixed
    # boundary values. A Levenberg-Marquardt damping keeps the step the minimum-norm one
    # instead of blowing up along those directions.
    S = disc.S.ravel()
    damping = RELATIVE_DAMPING * (np.trace(T) + t_f_weight * S @ S) / len(S)
    y = _banded_solve(T, damping, np.stack([disc.defect.ravel(), S], axis=1))
    y_d, y_s = y[:, 0], y[:, 1]
    lam = (y_d - y_s * (t_f_weight * (S @ y_d) / (1 + t_f_weight * (S @ y_s)))).reshape(n, N_STATE)
    step = np.zeros_like(W)
    step[:-1] += np.einsum("kif,ki->kf", P, lam)
    step[1:] += np.einsum("kif,ki->kf", Q, lam)
    return (W * step).T, t_f_weight * float(S @ lam.ravel())


def _banded_solve(T: np.ndarray, damping: float, rhs: np.ndarray) -> np.ndarray:
    """(T + damping I)^-1 rhs for symmetric positive semi-definite T with half-bandwidth
    2 N_STATE - 1, from its upper triangle."""
    u = 2 * N_STATE - 1
    bands = np.zeros((u + 1, len(T)))
    for d in range(u + 1):
        bands[u - d, d:] = np.diagonal(T, d)
    bands[u] += damping
    return solveh_banded(bands, rhs)
