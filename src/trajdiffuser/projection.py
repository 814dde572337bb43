"""Gauss-Newton projection of a trajectory onto the nonlinear dynamics.

A model sample follows the equations of motion only approximately (docs/benchmarks.md, "Sample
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
    free = np.flatnonzero(~fixed_entries(K).ravel())
    weights = np.ones(N_ROWS * K) if scale is None else np.asarray(scale, float)[:N_ROWS].ravel() ** 2
    weights = np.append(weights[free], t_f_scale ** 2)
    z, t_f = np.array(z, dtype=float), float(t_f)
    if not (np.isfinite(t_f) and t_f > 0 and np.all(np.isfinite(z))):  # nothing to propagate
        return Projection(z, t_f, [np.inf])
    disc = discretize(z[:N_STATE], z[N_STATE:], t_f, veh)
    defects = [_size(disc.defect)]
    for _ in range(iterations):
        step = _gauss_newton_step(disc, K, free, weights)
        for _halving in range(MAX_HALVINGS + 1):
            z_new, t_new = _apply(z, t_f, free, step)
            disc_new = discretize(z_new[:N_STATE], z_new[N_STATE:], t_new, veh) if t_new > 0 else None
            if disc_new is not None and _size(disc_new.defect) < defects[-1]:
                break
            step = 0.5 * step
        else:
            break
        z, t_f, disc = z_new, t_new, disc_new
        defects.append(_size(disc.defect))
    return Projection(z, t_f, defects)


def _size(defect: np.ndarray) -> float:
    value = float(np.abs(defect).sum())
    return value if np.isfinite(value) else np.inf


def _gauss_newton_step(disc, K: int, free: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """W J^T (J W J^T)^-1 d for d = x_end - x_{k+1}, J its Jacobian in the free entries and t_f."""
    n = K - 1
    J = np.zeros((n, N_STATE, N_ROWS, K))
    k = np.arange(n)
    J[k, :, :N_STATE, k] = disc.A
    J[k, :, :N_STATE, k + 1] = -np.eye(N_STATE)
    J[k, :, N_STATE:, k] = disc.B
    J[k, :, N_STATE:, k + 1] = disc.C
    J = np.concatenate([J.reshape(n * N_STATE, N_ROWS * K)[:, free], disc.S.reshape(-1, 1)], axis=1)
    JW = J * weights
    normal = JW @ J.T
    # J is rank-deficient by design: the roll rate cannot be torqued (r_T is on the roll axis)
    # and |q| is conserved, so some of the 14 (K-1) equations are redundant given the fixed
    # boundary values. A Levenberg-Marquardt damping of the normal equations keeps the step
    # the minimum-norm one instead of blowing up along those directions.
    damping = RELATIVE_DAMPING * np.trace(normal) / len(normal)
    return JW.T @ np.linalg.solve(normal + damping * np.eye(len(normal)), disc.defect.ravel())


def _apply(z: np.ndarray, t_f: float, free: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, float]:
    flat = z.ravel().copy()
    flat[free] -= step[:-1]
    return flat.reshape(z.shape), t_f - float(step[-1])
