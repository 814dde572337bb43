"""Infeasibility known before any solve: necessary conditions that a problem fails.

Each check is a proof, not a heuristic: when it fires, no trajectory of the continuous-time
problem exists (the vehicle above the ground at all times), so `solve` answers `infeasible`
in microseconds instead of stalling for 50 SCvx iterations. A check that cannot decide says
nothing. Measured on the 20,000-problem training set (docs/journal.md): none of the
16,718 problems SCvx solved is flagged.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import brentq

if TYPE_CHECKING:
    from .problem import Problem

# a conserved roll rate above this cannot be removed within SCvx's tolerances (nu_tol 1e-6)
ROLL_RATE_TOL = 1e-6  # [rad/s]
# how far below the ground the best braking must end before it is called infeasible: far above
# the root finder's and the arithmetic's error, far below any distance that matters
BRAKING_TOL = 1e-6  # [-]
MISSION_TOL = 1e-9  # an initial state this far inside a mission constraint's boundary counts as on it


def infeasibility_reason(problem: "Problem") -> str | None:
    """The first necessary condition `problem` fails, as a sentence, or None."""
    reason = initial_state_outside_mission_constraints(problem)
    if reason is not None:
        return reason
    if problem.thrust_to_weight < 1.0:
        return (f"maximum thrust-to-weight T_max/(m_wet*|g|) = {problem.thrust_to_weight:.3f} < 1: "
                "the vehicle cannot stop its descent")
    roll = conserved_roll_rate(problem)
    if roll is not None and abs(roll) > ROLL_RATE_TOL:
        return (f"omega0 has a rate of {roll:.3g} rad/s about the thrust axis (body r_T_B): the thrust "
                "exerts no torque about that axis and J_B is symmetric about it, so the rate is conserved "
                "and the final condition omega = 0 cannot be met")
    braking = braking_height(problem)
    if braking is not None and braking < -BRAKING_TOL:
        return (f"the vehicle cannot brake in time: even at full thrust straight up, burning fuel as fast as "
                f"T_max allows, its vertical speed reaches v_f only {-braking:.3g} below the ground "
                f"(r0 up {_up(problem, problem.r0):.3g}, v0 up {_up(problem, problem.v0):.3g}, "
                f"T/W {problem.thrust_to_weight:.3f})")
    return None


def initial_state_outside_mission_constraints(problem: "Problem") -> str | None:
    """The initial state is fixed: outside the glide-slope cone, past the tilt bound or above
    the rate bound, no trajectory meets the constraint at node 0."""
    from .optimizer.socp import mission_values

    x0 = problem.x0[:, None]
    for name, g in mission_values(x0, problem).items():
        if g[0] > MISSION_TOL:
            if name == "glideslope":
                elevation = math.degrees(math.atan2(x0[0, 0], math.hypot(x0[1, 0], x0[2, 0])))
                what = (f"the initial position is outside the glide-slope cone of {problem.glideslope_deg:g} deg "
                        f"(its elevation above the pad is {elevation:.3g} deg)")
            elif name == "tilt":
                what = f"the initial attitude tilts body e1 past tilt_max_deg = {problem.tilt_max_deg:g} deg"
            else:
                what = (f"|omega0| = {math.degrees(float(np.linalg.norm(problem.omega0))):.4g} deg per unit time "
                        f"is above omega_max_deg = {problem.omega_max_deg:g}")
            return what + ", and the initial state is fixed"
    return None


def conserved_roll_rate(problem: "Problem") -> float | None:
    """omega . a for a = r_T_B / |r_T_B| when that rate is conserved, else None.

    The thrust's torque r_T x T has no component along a; if J_B is symmetric about a
    (J = lam a a^T + mu (I - a a^T)), Euler's equation gives lam d(omega . a)/dt = 0."""
    r_T = np.asarray(problem.r_T_B)
    if not np.any(r_T):
        return None  # no thrust torque at all: not this check's case
    a = r_T / np.linalg.norm(r_T)
    J = np.asarray(problem.J_B)
    lam = float(a @ J @ a)
    mu = (float(np.trace(J)) - lam) / 2.0
    symmetric = lam * np.outer(a, a) + mu * (np.eye(3) - np.outer(a, a))
    if np.abs(J - symmetric).max() > 1e-9 * np.abs(J).max():
        return None
    return float(np.asarray(problem.omega0) @ a)


def braking_height(problem: "Problem") -> float | None:
    """The altitude at which the best possible braking brings the vertical speed to v_f's.

    Bound: the upward acceleration is at most T_max / m(t) - |g|, and m(t) >= m_wet - alpha_m
    T_max t (the fastest burn), so the vertical speed v(t) <= v_up(t) and the altitude h(t) <=
    h_up(t), both in closed form (u = 1 - beta t, beta = alpha_m T_max / m_wet):
        v_up(t) = v0 - ln(u) / alpha_m - |g| t
        h_up(t) = h0 + v0 t - |g| t^2 / 2 + (u ln u - u + 1) / (alpha_m beta).
    The final speed needs t_f >= t*, the first time v_up(t*) = v_f; if h_up(t*) < 0, every
    trajectory is below the ground at t*. None: no verdict (already rising or as slow as v_f,
    or v_f not reachable before the dry mass, where the bound changes)."""
    g = float(np.linalg.norm(problem.g))
    h0, v0, vf = _up(problem, problem.r0), _up(problem, problem.v0), _up(problem, problem.v_f)
    alpha, T_max, m_wet = problem.alpha_m, problem.T_max, problem.m_wet
    if v0 >= vf or T_max / m_wet <= g:
        return None
    if alpha == 0.0:  # constant mass: constant best deceleration
        a = T_max / m_wet - g
        t_star = (vf - v0) / a
        return h0 + v0 * t_star + 0.5 * a * t_star ** 2
    beta = alpha * T_max / m_wet
    t_dry = (m_wet - problem.m_dry) / (alpha * T_max)  # the fastest burn reaches the dry mass

    def mass_ratio(t: float) -> float:  # m(t) / m_wet at the fastest burn, > 0 (round-off at m_dry ~ 0)
        return max(1.0 - beta * t, 1e-300)

    def v_up(t: float) -> float:
        return v0 - math.log(mass_ratio(t)) / alpha - g * t

    def h_up(t: float) -> float:
        u = mass_ratio(t)
        return h0 + v0 * t - 0.5 * g * t * t + (u * math.log(u) - u + 1.0) / (alpha * beta)

    if v_up(t_dry) < vf:
        return None
    t_star = brentq(lambda t: v_up(t) - vf, 0.0, t_dry, xtol=1e-13, rtol=1e-13)
    return h_up(t_star)


def _up(problem: "Problem", vector) -> float:
    """The component of an inertial vector along 'up' (against gravity)."""
    g = np.asarray(problem.g)
    return float(np.dot(vector, -g / np.linalg.norm(g)))
