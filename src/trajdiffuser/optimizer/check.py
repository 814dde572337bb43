"""Independent check of a solution against the nonlinear dynamics and the node constraints.

The first-order-hold controls of the solution are propagated from the initial state with a
tight-tolerance adaptive integrator (LSODA, DOP853 for an interval LSODA does not finish),
interval after interval (the control's kinks are
at the nodes), and compared with the solution's nodes. It uses neither the RK4 of the
discretization nor the vectorized equations of motion, so an error there cannot hide itself.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.integrate import ODEintWarning, odeint, solve_ivp

from ..layout import CONTROL, STATE
from ..problem import Problem
from .socp import mission_values, stc_value

TERMINAL_TOL = 1e-3  # terminal position and velocity error of the propagated trajectory
CONSTRAINT_TOL = 1e-6  # node constraint violation
RTOL, ATOL = 1e-10, 1e-10  # integrator tolerances
LSODA_MAX_STEPS = 20000  # per interval; an interval that needs more is integrated by DOP853


@dataclass(frozen=True)
class CheckReport:
    terminal_position_error: float  # |r(t_f) - 0| of the propagated trajectory
    terminal_velocity_error: float  # |v(t_f) - v_f|
    max_node_state_error: float  # max over nodes of |x_propagated(t_k) - x_k|
    max_constraint_violation: float  # max over nodes and constraints (see `violations`)
    violations: dict  # per constraint, max violation at the nodes (>= 0)
    passed: bool
    violation_nodes: dict = field(default_factory=dict)  # per violated constraint (> tolerance), its worst node

    def to_dict(self) -> dict:
        return asdict(self)


def propagate(problem: Problem, z: np.ndarray, t_f: float) -> np.ndarray:
    """States at the nodes (14 x K) from the initial state under the FOH controls of z, one
    interval at a time (the thrust's kinks are at the nodes).

    LSODA (ODEPACK, scipy's odeint) at RTOL / ATOL: 1.5-2.5x faster here than DOP853 through
    solve_ivp, whose stepping runs in Python, and the same nodes to 4e-9 (docs/journal.md).
    An interval LSODA does not finish is integrated again with DOP853."""
    K = z.shape[1]
    U = z[CONTROL]
    dt = t_f / (K - 1)
    rhs = _scalar_rhs(problem)
    x = problem.x0.astype(float)
    out = np.empty((14, K))
    out[:, 0] = x
    for k in range(K - 1):
        args = (U[:, k].tolist(), (U[:, k + 1] - U[:, k]).tolist(), dt)
        with warnings.catch_warnings():  # an unfinished interval is handled below, not warned about
            warnings.simplefilter("ignore", ODEintWarning)
            y, info = odeint(rhs, x, [0.0, dt], args=args, rtol=RTOL, atol=ATOL, tfirst=True, mxstep=LSODA_MAX_STEPS,
                             full_output=True)
        if info["message"] != "Integration successful.":
            y = solve_ivp(rhs, (0.0, dt), x, method="DOP853", rtol=RTOL, atol=ATOL, args=args).y.T
        x = y[-1]
        out[:, k + 1] = x
    return out


def _scalar_rhs(problem: Problem):
    """The equations of motion for one state, in plain floats: an independent implementation
    of dynamics.f (which is vectorized numpy), and ~5x faster for one state at a time."""
    g1, g2, g3 = problem.g
    a_m = problem.alpha_m
    rx, ry, rz = problem.r_T_B
    J = np.array(problem.J_B)
    Ji = np.linalg.inv(J)
    (J11, J12, J13), (J21, J22, J23), (J31, J32, J33) = J.tolist()
    (I11, I12, I13), (I21, I22, I23), (I31, I32, I33) = Ji.tolist()

    def rhs(t, y, u0, du, dt):
        lam = t / dt
        T1, T2, T3 = u0[0] + lam * du[0], u0[1] + lam * du[1], u0[2] + lam * du[2]
        _, _, _, v1, v2, v3, q0, q1, q2, q3, w1, w2, w3, m = y.tolist()
        # C_{I<-B}(q) T
        F1 = (q0*q0 + q1*q1 - q2*q2 - q3*q3) * T1 + 2*(q1*q2 - q0*q3) * T2 + 2*(q1*q3 + q0*q2) * T3
        F2 = 2*(q1*q2 + q0*q3) * T1 + (q0*q0 - q1*q1 + q2*q2 - q3*q3) * T2 + 2*(q2*q3 - q0*q1) * T3
        F3 = 2*(q1*q3 - q0*q2) * T1 + 2*(q2*q3 + q0*q1) * T2 + (q0*q0 - q1*q1 - q2*q2 + q3*q3) * T3
        Jw1, Jw2, Jw3 = J11*w1 + J12*w2 + J13*w3, J21*w1 + J22*w2 + J23*w3, J31*w1 + J32*w2 + J33*w3
        M1 = (ry*T3 - rz*T2) - (w2*Jw3 - w3*Jw2)
        M2 = (rz*T1 - rx*T3) - (w3*Jw1 - w1*Jw3)
        M3 = (rx*T2 - ry*T1) - (w1*Jw2 - w2*Jw1)
        return [v1, v2, v3, F1 / m + g1, F2 / m + g2, F3 / m + g3,
                0.5 * (-w1*q1 - w2*q2 - w3*q3), 0.5 * (w1*q0 + w3*q2 - w2*q3),
                0.5 * (w2*q0 - w3*q1 + w1*q3), 0.5 * (w3*q0 + w2*q1 - w1*q2),
                I11*M1 + I12*M2 + I13*M3, I21*M1 + I22*M2 + I23*M3, I31*M1 + I32*M2 + I33*M3,
                -a_m * math.sqrt(T1*T1 + T2*T2 + T3*T3)]

    return rhs


def node_violations(problem: Problem, z: np.ndarray) -> dict[str, float]:
    """Max violation (>= 0) of each constraint over the nodes of z."""
    X, U = z[STATE], z[CONTROL]
    thrust = np.linalg.norm(U, axis=0)
    cos_d = max(math.cos(math.radians(problem.delta_max_deg)), 0.0)
    v = {
        "initial_state": np.abs(X[:, 0] - problem.x0).max(),
        "final_position": np.abs(X[0:3, -1]).max(),
        "final_velocity": np.abs(X[3:6, -1] - np.array(problem.v_f)).max(),
        "final_attitude": np.abs(X[6:10, -1] - np.array(problem.q_f)).max(),
        "final_rate": np.abs(X[10:13, -1]).max(),
        "final_thrust_lateral": np.abs(U[1:3, -1]).max(),
        "m_dry": max(0.0, (problem.m_dry - X[13]).max()),
        "altitude": max(0.0, (-X[0]).max()),
        "T_min": max(0.0, (problem.T_min - thrust).max()),
        "T_max": max(0.0, (thrust - problem.T_max).max()),
        "gimbal": max(0.0, (cos_d * thrust - U[0]).max()),
    }
    if problem.stc_aoa is not None:
        h = stc_value(X, problem.stc_aoa.V_alpha, math.radians(problem.stc_aoa.alpha_max_deg))
        v["stc_aoa"] = max(0.0, h.max())
    for name, g in mission_values(X, problem).items():
        v[name] = max(0.0, float(g.max()))
    return {k: float(val) for k, val in v.items()}


def mission_violation_nodes(problem: Problem, z: np.ndarray, tol: float = CONSTRAINT_TOL) -> dict[str, int]:
    """For each mission constraint violated by more than `tol` at some node, that worst node
    (nothing to compute for a problem without mission constraints)."""
    if not problem.mission_constraints:
        return {}
    return {name: int(np.argmax(g)) for name, g in mission_values(z[STATE], problem).items() if g.max() > tol}


def check_solution(problem: Problem, z: np.ndarray, t_f: float) -> CheckReport:
    X = z[STATE]
    Xp = propagate(problem, z, t_f)
    pos_err = float(np.linalg.norm(Xp[0:3, -1]))
    vel_err = float(np.linalg.norm(Xp[3:6, -1] - np.array(problem.v_f)))
    node_err = float(np.abs(Xp - X).max())
    viol = node_violations(problem, z)
    worst = max(viol.values())
    passed = pos_err <= TERMINAL_TOL and vel_err <= TERMINAL_TOL and worst <= CONSTRAINT_TOL
    return CheckReport(pos_err, vel_err, node_err, worst, viol, bool(passed), mission_violation_nodes(problem, z))
