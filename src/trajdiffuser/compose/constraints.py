"""Inequality constraints on physical trajectories, in torch, for ConstraintEnergy.

A constraint maps z (N, 17, K) (layout.py: r, v, q, omega, m, T_B; the paper's units) and
t_f (N,) to values (N, M) that are <= 0 where satisfied and > 0 where violated. Each is
differentiable almost everywhere, so that -grad of its ConstraintEnergy points to feasibility.

The velocity-triggered angle-of-attack STC (paper Eq. "velocity triggered diffusion"):
violated exactly where

    |v| > V_alpha   and   -e1 . C_{B<-I}(q) v < cos(alpha_max) |v|,

i.e. where both  s = |v| - V_alpha > 0  (trigger, = -g_alpha)  and
c = cos(alpha_max) |v| + a . v > 0  (constraint condition c_alpha of the cSTC), with
a = C_{I<-B}(q) e1 the body axis in the inertial frame (e1 . C_{B<-I} v = a . v). The
violation returned is the logical AND as a minimum,

    stc = min(s, c):   > 0 iff violated,  <= 0 iff satisfied,

whose negative part -stc = max(V_alpha - |v|, -c) is the satisfied amount of the paper's
satisfaction logic "not triggered OR c <= 0" (Eq. statetrigenergyneg). It is piecewise smooth
(kinks where s = c) and both branches are speeds, so one lambda weighs them alike. The cSTC
form of the optimizer, h = -min(g, 0) c = relu(s) c (optimizer/socp.stc_value), has the
same positive set and is available as form="cstc"; it is zero (no gradient, no satisfied
amount) wherever the trigger is off. The quaternion is normalized first (samples are not unit).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ..layout import Q, R, T, V

ConstraintFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class Inequality:
    """A named constraint fn(z, t_f) <= 0 whose output is flattened to (N, M)."""

    def __init__(self, fn: ConstraintFn, name: str | None = None) -> None:
        self.fn = fn
        self.name = name or getattr(fn, "__name__", "inequality")

    def __call__(self, z: torch.Tensor, t_f: torch.Tensor) -> torch.Tensor:
        g = self.fn(z, t_f)
        if g.shape[0] != z.shape[0]:
            raise ValueError(f"{self.name}: output batch {g.shape[0]} != input batch {z.shape[0]}")
        return g.reshape(z.shape[0], -1)

    def __repr__(self) -> str:
        return f"Inequality({self.name})"


def inequality(fn: ConstraintFn, name: str | None = None) -> Inequality:
    """Any differentiable fn(z, t_f) -> (N, ...) with <= 0 meaning satisfied, as a constraint."""
    return fn if isinstance(fn, Inequality) and name is None else Inequality(fn, name)


def all_of(*constraints: ConstraintFn) -> Inequality:
    """Several constraints at once: their (N, M_i) values side by side."""
    cons = [inequality(c) for c in constraints]
    return Inequality(lambda z, t_f: torch.cat([c(z, t_f) for c in cons], dim=1),
                      " & ".join(c.name for c in cons))


# ---------------------------------------------------------------------------------------
# the velocity-triggered angle-of-attack STC
# ---------------------------------------------------------------------------------------

def body_axis(q: torch.Tensor) -> torch.Tensor:
    """a = C_{I<-B}(q / |q|) e1 for q (N, 4, K) scalar-first q_{B<-I}: (N, 3, K), inertial.

    The first column of dynamics.dcm_inertial_from_body, on the normalized quaternion.
    """
    q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True).clamp(min=1e-12)
    q0, q1, q2, q3 = q.unbind(dim=1)
    return torch.stack([q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3,
                        2 * (q1 * q2 + q0 * q3),
                        2 * (q1 * q3 - q0 * q2)], dim=1)


def stc_aoa_violation(z: torch.Tensor, V_alpha: float = 2.0, alpha_max_deg: float = 10.0,
                      form: str = "min") -> torch.Tensor:
    """(N, K): min(|v| - V_alpha, cos(alpha_max)|v| + a.v), > 0 exactly where the STC is violated.

    form="cstc" gives the optimizer's h = relu(|v| - V_alpha) * c instead (same positive set).
    """
    v = z[:, V, :]
    speed = torch.linalg.vector_norm(v, dim=1)
    c = math.cos(math.radians(alpha_max_deg)) * speed + (body_axis(z[:, Q, :]) * v).sum(dim=1)
    s = speed - V_alpha
    if form == "min":
        return torch.minimum(s, c)
    if form == "cstc":
        return torch.relu(s) * c
    raise ValueError(f"form must be 'min' or 'cstc', got {form!r}")


def stc_aoa(V_alpha: float = 2.0, alpha_max_deg: float = 10.0, form: str = "min") -> Inequality:
    """The STC as a constraint fn(z, t_f) (paper values V_alpha = 2, alpha_max = 10 deg)."""
    return Inequality(lambda z, t_f: stc_aoa_violation(z, V_alpha, alpha_max_deg, form), "stc_aoa")


# ---------------------------------------------------------------------------------------
# further examples (paper Eqs. state_constraints1, control_constraints1, and a glideslope)
# ---------------------------------------------------------------------------------------

def _thrust_norm(z: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(z[:, T, :], dim=1)


def thrust_bounds(T_min: float, T_max: float) -> Inequality:
    """T_min <= |T_B| <= T_max at every node: (N, 2K) = [T_min - |T|, |T| - T_max]."""
    def g(z: torch.Tensor, t_f: torch.Tensor) -> torch.Tensor:
        norm = _thrust_norm(z)
        return torch.cat([T_min - norm, norm - T_max], dim=1)
    return Inequality(g, "thrust_bounds")


def gimbal(delta_max_deg: float) -> Inequality:
    """Thrust within delta_max of body e1: cos(delta_max)|T| - T_1 <= 0, (N, K)."""
    cos_d = math.cos(math.radians(delta_max_deg))
    return Inequality(lambda z, t_f: cos_d * _thrust_norm(z) - z[:, T.start, :], "gimbal")


def glideslope(gamma_deg: float) -> Inequality:
    """Position inside the cone over the landing site: tan(gamma)|r_lateral| - r_up <= 0, (N, K).

    gamma is the smallest elevation of the vehicle above the horizontal as seen from the pad
    (r = 0); r_up is row 0, r_lateral rows 1..2. The final node (r = 0) is on the apex: 0.
    """
    tan_g = math.tan(math.radians(gamma_deg))
    def g(z: torch.Tensor, t_f: torch.Tensor) -> torch.Tensor:
        r = z[:, R, :]
        return tan_g * torch.linalg.vector_norm(r[:, 1:3, :], dim=1) - r[:, 0, :]
    return Inequality(g, "glideslope")


def max_time(t_f_max: float) -> Inequality:
    """t_f <= t_f_max, (N, 1): an example on the time of flight."""
    return Inequality(lambda z, t_f: (t_f - t_f_max)[:, None], "max_time")
