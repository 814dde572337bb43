"""What both subproblem backends share: the structure they are built for, the solution
record they return, the solver names, and the angle-of-attack cSTC with its linearization.

Free of CVXPY, so that the default backend (conic.py) starts without importing it (~1 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..dynamics import dcm_inertial_from_body

# The solvers that subproblem.py's CVXPY model drives. The default, "clarabel", is Clarabel
# without CVXPY (conic.py); "clarabel-cvxpy" is the same solver through the model (the reference).
CVXPY_SOLVER_NAMES = ("clarabel-cvxpy", "ecos", "qoco")
SOLVERS = ("clarabel", *CVXPY_SOLVER_NAMES)


@dataclass(frozen=True)
class Structure:
    """What fixes a subproblem's shape: nodes and which optional constraints it carries."""

    K: int
    stc_aoa: bool
    glideslope: bool = False
    tilt: bool = False
    rate: bool = False

    @staticmethod
    def of(problem) -> "Structure":
        return Structure(problem.K, problem.stc_aoa is not None, problem.glideslope_deg is not None,
                         problem.tilt_max_deg is not None, problem.omega_max_deg is not None)


# ---------------------------------------------------------------------------------------
# mission constraints, each a second-order cone at every node (convex as they stand)
# ---------------------------------------------------------------------------------------

def glideslope_cot(glideslope_deg: float) -> float:
    """cot(gamma_gs): the cone tan(gamma) |(r_2, r_3)| <= r_1 is |(r_2, r_3)| <= cot(gamma) r_1."""
    return 1.0 / math.tan(math.radians(glideslope_deg))


def tilt_bound(tilt_max_deg: float) -> float:
    """The bound on |(q_2, q_3)|: for a unit quaternion the up component of body e1 is
    1 - 2 (q_2^2 + q_3^2) >= cos(theta_max)  <=>  |(q_2, q_3)| <= sqrt((1 - cos theta_max) / 2),
    a second-order cone in q (no linearization needed)."""
    return math.sqrt(max(0.0, (1.0 - math.cos(math.radians(tilt_max_deg))) / 2.0))


def mission_values(X: np.ndarray, problem) -> dict[str, np.ndarray]:
    """Per node, each mission constraint's g(x) with g <= 0 satisfied (the check's measure)."""
    out: dict[str, np.ndarray] = {}
    if problem.glideslope_deg is not None:  # in position units: |(r_2, r_3)| tan(gamma) - r_1
        out["glideslope"] = np.linalg.norm(X[1:3], axis=0) * math.tan(math.radians(problem.glideslope_deg)) - X[0]
    if problem.tilt_max_deg is not None:  # in units of the cosine: cos(theta_max) - up component of e1
        out["tilt"] = math.cos(math.radians(problem.tilt_max_deg)) - (1.0 - 2.0 * (X[8] ** 2 + X[9] ** 2))
    if problem.omega_max_deg is not None:  # in rad per unit time
        out["omega_max"] = np.linalg.norm(X[10:13], axis=0) - math.radians(problem.omega_max_deg)
    return out


@dataclass(frozen=True)
class SubproblemSolution:
    """What either backend (this CVXPY model or conic.ClarabelSubproblem) returns."""

    status: str  # CVXPY's words: optimal, optimal_inaccurate, infeasible, ... or solver_error: ...
    X: np.ndarray | None  # (14, K) the new state iterate, None if the solve failed
    U: np.ndarray | None  # (3, K)
    sigma: float  # t_f
    nu: np.ndarray | None  # (14, K-1) virtual control
    s_stc: np.ndarray | None  # (K,) STC slack, empty without the cSTC
    cost: float  # the subproblem's objective
    solver_s: float  # time inside the conic solver

    @property
    def solved(self) -> bool:
        return self.X is not None

    @staticmethod
    def failed(status: str, solver_s: float = 0.0) -> "SubproblemSolution":
        return SubproblemSolution(status, None, None, math.nan, None, None, math.nan, solver_s)


# ---------------------------------------------------------------------------------------
# the velocity-triggered angle-of-attack cSTC, h(v, q) = -min(g, 0) * c
# ---------------------------------------------------------------------------------------

def stc_value(X: np.ndarray, V_alpha: float, alpha_max: float) -> np.ndarray:
    """h at every node (K,); h <= 0 means satisfied."""
    v = X[3:6, :].T
    speed = np.linalg.norm(v, axis=1)
    g = V_alpha - speed
    body_axis = dcm_inertial_from_body(X[6:10, :].T)[:, :, 0]  # C_{I<-B} e1, inertial
    c = math.cos(alpha_max) * speed + np.sum(body_axis * v, axis=1)
    return -np.minimum(g, 0.0) * c


# Near the trigger the product form linearizes to nothing on the untriggered side (min(g, 0) = 0
# there), so a subproblem can push a node past V_alpha with the angle of attack violated, and SCvx
# zigzags across the trigger until its trust region freezes, even when started from the STC
# optimum itself (docs/journal.md, sessions 26-27). Within a band about the trigger each node
# keeps instead one of the two branches that satisfy the cSTC, picked from the reference: its
# angle of attack (c <= 0) where the reference holds it, or is triggered and misses it by less
# than a margin; else its speed (|v| <= V_alpha). Each branch is a restriction of the cSTC, so a
# subproblem that meets it meets the cSTC to first order; the margin keeps a triggered node that
# sits on both boundaries from flipping branch every iteration (a node held to its angle keeps
# c <= 0, so it stays there while in the band). Measured on two fresh seeds: from STC optima
# with 1 % noise where the STC binds, median 8-8.5 -> 4 iterations; cold 21 -> 19 and 18 -> 18,
# no optimum's t_f higher on those seeds (docs/solver.md).
STC_BAND = 0.025  # half-width of the band about the trigger, a fraction of V_alpha
STC_AOA_MARGIN = 0.01  # a triggered node with c below this (a fraction of V_alpha; c is a speed) keeps its angle


def stc_linearization(X: np.ndarray, V_alpha: float, alpha_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The cSTC as the subproblem imposes it, h + H . (dv, dq) <= s at every node: H (7, K), h (K).

    Away from the trigger: h = -min(g, 0) c and its gradient. Within the band: the branch kept
    (above), scaled so that its slack bounds the h the merit charges from above (the angle's
    by the band's largest |v| - V_alpha, the speed's by max(c, band))."""
    v = X[3:6, :].T
    q = X[6:10, :].T
    speed = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    g = V_alpha - speed
    a = dcm_inertial_from_body(q)[:, :, 0]
    c = math.cos(alpha_max) * speed + np.sum(a * v, axis=1)
    q0, q1, q2, q3 = q.T
    da = np.stack([  # d a / d q_i, each (K, 3)
        np.stack([q0, q3, -q2], 1), np.stack([q1, q2, q3], 1),
        np.stack([-q2, q1, -q0], 1), np.stack([-q3, q0, q1], 1)], axis=1) * 2.0
    dc_dv = math.cos(alpha_max) * v / speed[:, None] + a
    dc_dq = np.einsum("kij,kj->ki", da, v)
    unit_v = v / speed[:, None]  # d|v| / dv = -dg / dv
    band = STC_BAND * V_alpha
    triggered = (g < -band)[:, None]
    near = np.abs(g) <= band
    angle = near & ((c <= 0) | ((g < 0) & (c <= STC_AOA_MARGIN * V_alpha)))
    hold_angle, hold_speed = angle[:, None], (near & ~angle)[:, None]
    scale_speed = np.maximum(c, band)[:, None]  # h ~ (|v| - V_alpha) c: c multiplies the speed's excess
    dh_dv = (triggered * (unit_v * c[:, None] - g[:, None] * dc_dv) + hold_angle * band * dc_dv
             + hold_speed * scale_speed * unit_v)
    dh_dq = triggered * (-g[:, None] * dc_dq) + hold_angle * band * dc_dq
    h = np.where(triggered[:, 0], -g * c, 0.0) + np.where(hold_angle[:, 0], band * c, 0.0) + np.where(
        hold_speed[:, 0], scale_speed[:, 0] * (speed - V_alpha), 0.0)
    return np.hstack([dh_dv, dh_dq]).T, h
