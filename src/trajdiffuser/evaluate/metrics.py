"""Sample-quality metrics, all in physical (non-dimensional problem) units.

Dynamics violation (the paper's figure): for each interval k the state at node k is
propagated with the nonlinear 6-DoF dynamics under the sample's first-order-hold thrust over
the sample's own t_f, and compared with the sample's node k+1:

    d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f)       (14 per-variable errors, k = 0..K-2)

A state group's violation at a node is the Euclidean norm of its slice of d_k (r, v, q, omega,
m). The reference for "small" is the straight-line guess below, which satisfies the boundary
conditions but not the dynamics.
"""

from __future__ import annotations

import numpy as np

from ..dynamics import Vehicle
from ..layout import GROUPS, N_STATE, Trajectory
from ..optimizer.discretize import propagate_intervals
from ..problem import Problem

STATE_GROUPS = ("r", "v", "q", "omega", "m")


def node_defects(z: np.ndarray, t_f: float, problem: Problem) -> np.ndarray:
    """(K-1, 14) per-variable dynamics errors of one trajectory; NaN if t_f is not positive."""
    K = z.shape[1]
    if not (np.isfinite(t_f) and t_f > 0 and np.all(np.isfinite(z))):
        return np.full((K - 1, N_STATE), np.nan)
    x, u = z[:N_STATE], z[N_STATE:]
    end = propagate_intervals(x, u, float(t_f), Vehicle.from_problem(problem))
    return x[:, 1:].T - end


def group_violations(defects: np.ndarray) -> dict[str, np.ndarray]:
    """Per-node Euclidean norm of each state group's slice of the defects (..., K-1, 14)."""
    return {g: np.linalg.norm(defects[..., GROUPS[g]], axis=-1) for g in STATE_GROUPS}


def straight_line_guess(problem: Problem) -> Trajectory:
    """Boundary-respecting straight line: r, v, omega and m linear from the initial to the final
    values (final mass m_dry, as Szmuk's initialization), q by normalized linear interpolation
    from q0 to q_f, thrust m |g| along body e1, t_f = t_f_guess."""
    K = problem.K
    a = np.linspace(0.0, 1.0, K)
    lerp = lambda start, end: np.outer(np.asarray(start, float), 1 - a) + np.outer(np.asarray(end, float), a)  # noqa: E731
    z = np.zeros((17, K))
    z[GROUPS["r"]] = lerp(problem.r0, (0.0, 0.0, 0.0))
    z[GROUPS["v"]] = lerp(problem.v0, problem.v_f)
    q = lerp(problem.q0, problem.q_f)
    z[GROUPS["q"]] = q / np.linalg.norm(q, axis=0)
    z[GROUPS["omega"]] = lerp(problem.omega0, (0.0, 0.0, 0.0))
    z[13] = (1 - a) * problem.m_wet + a * problem.m_dry
    z[14] = z[13] * float(np.linalg.norm(problem.g))
    return Trajectory(z, problem.t_f_guess)


def quaternion_norm_error(z: np.ndarray) -> np.ndarray:
    """| |q_k| - 1 | at every node, (..., K); inf for samples that overflow."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.abs(np.linalg.norm(z[..., GROUPS["q"], :], axis=-2) - 1.0)


def mass_increase(z: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Number of intervals where the mass grows (it can only fall: dm/dt = -alpha |T|), (...)."""
    m = z[..., 13, :]
    return np.sum(np.diff(m, axis=-1) > tol, axis=-1)
