"""Sample-quality metrics, all in physical (non-dimensional problem) units.

Dynamics violation (the paper's figure): for each interval k the state at node k is
propagated with the nonlinear 6-DoF dynamics under the sample's first-order-hold thrust over
the sample's own t_f, and compared with the sample's node k+1:

    d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f)       (14 per-variable errors, k = 0..K-2)

A state group's violation at a node is the Euclidean norm of its slice of d_k (r, v, q, omega,
m). The reference for "small" is the straight-line guess below, which satisfies the boundary
conditions but not the dynamics. (Both build on the optimizer's: node_defects is
optimizer.discretize's, the guess is the optimizer's cold start with the attitude interpolated.)
"""

from __future__ import annotations

import numpy as np

from ..layout import GROUPS, M_ROW, OMEGA, Q, Trajectory
from ..optimizer import cold_start
from ..optimizer.discretize import node_defects
from ..problem import Problem

STATE_GROUPS = ("r", "v", "q", "omega", "m")


__all__ = ["STATE_GROUPS", "node_defects", "group_violations", "straight_line_guess", "quaternion_norm_error",
           "mass_increase"]


def group_violations(defects: np.ndarray) -> dict[str, np.ndarray]:
    """Per-node Euclidean norm of each state group's slice of the defects (..., K-1, 14)."""
    return {g: np.linalg.norm(defects[..., GROUPS[g]], axis=-1) for g in STATE_GROUPS}


def straight_line_guess(problem: Problem) -> Trajectory:
    """Boundary-respecting straight line: the optimizer's cold start (r, v and m linear from the
    initial to the final values, final mass m_dry; thrust m |g| along body e1; t_f =
    t_f_guess) with the attitude interpolated too, so that every boundary condition holds: q
    by normalized linear interpolation from q0 to q_f, omega linear from omega0 to 0. (The
    cold start's identity attitude and zero rate have no q or omega defect at all, so they
    could not serve as the reference scale of those groups.)"""
    z = np.array(cold_start(problem).z)
    a = np.linspace(0.0, 1.0, problem.K)
    q = _lerp(problem.q0, problem.q_f, a)
    z[Q] = q / np.linalg.norm(q, axis=0)
    z[OMEGA] = _lerp(problem.omega0, (0.0, 0.0, 0.0), a)
    return Trajectory(z, problem.t_f_guess)


def _lerp(start, end, a: np.ndarray) -> np.ndarray:
    return np.outer(np.asarray(start, float), 1 - a) + np.outer(np.asarray(end, float), a)


def quaternion_norm_error(z: np.ndarray) -> np.ndarray:
    """| |q_k| - 1 | at every node, (..., K); inf for samples that overflow."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.abs(np.linalg.norm(z[..., GROUPS["q"], :], axis=-2) - 1.0)


def mass_increase(z: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Number of intervals where the mass grows (it can only fall: dm/dt = -alpha |T|), (...)."""
    m = z[..., M_ROW, :]
    return np.sum(np.diff(m, axis=-1) > tol, axis=-1)
