"""The convex subproblem of SCvx (paper Eqs. cost_function .. trust_regions), built once.

Everything that changes between iterations *or between problems of the same structure* is a
CVXPY Parameter, so the problem is canonicalized once (DPP) and each iteration only
re-maps parameters and re-solves. Structure = (K, whether the angle-of-attack STC is on).

It is written in deviation form about the reference (X_ref, U_ref, sigma_ref): the variables
are the step dX, dU, dsigma, and the linearized dynamics (Eq. dynamics1) read

    dx_{k+1} = A_k dx_k + B_k du_k + C_k du_{k+1} + S_k dsigma + d_k + nu_k,

with d_k = x_ref,k propagated to the end of its interval minus x_ref,k+1 (the defect). This
equals Eq. dynamics1 exactly, keeps the problem DPP without products of parameters, and makes
the trust-region penalty a plain quadratic: Clarabel receives it as the QP matrix P instead
of K second-order cones.

Objective (paper Eq. cost_function, with squared / proximal trust-region terms):
    sigma + w_nu (|nu|_1 + |s|_1) + w_tr sum_k (|dx_k|^2 + |du_k|^2) + w_sigma dsigma^2
          [+ w_reg |T_lateral|^2, off by default]
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from ..dynamics import dcm_inertial_from_body
from ..layout import N_CONTROL, N_STATE
from ..problem import Problem
from .discretize import Discretization

SOLVERS = {"clarabel": cp.CLARABEL, "ecos": cp.ECOS, "qoco": "QOCO"}
# Clarabel spends ~40 % of its time in iterative refinement, which this (deviation-form, well
# scaled) subproblem does not need: off by default (13.2 -> 8.4 ms per solve, same iterates on
# the tuning set). A solve that fails without it is retried with Clarabel's defaults.
# ECOS's default tolerances (1e-8, relative) leave node constraint violations ~1e-6, at the
# nonlinear check's limit; tighter ones cost about one interior-point iteration.
SOLVER_OPTIONS: dict[str, dict] = {"clarabel": {"iterative_refinement_enable": False},
                                   "ecos": {"feastol": 1e-10, "abstol": 1e-10, "reltol": 1e-10}}


@dataclass(frozen=True)
class Structure:
    K: int
    stc_aoa: bool


class Subproblem:
    """One compiled SOCP per structure; `set_problem`, then `set_iterate` + `solve` per iteration."""

    def __init__(self, structure: Structure) -> None:
        self.structure = structure
        K = structure.K
        n = K - 1
        nx, nu_ = N_STATE, N_CONTROL
        self.dX = cp.Variable((nx, K), name="dX")
        self.dU = cp.Variable((nu_, K), name="dU")
        self.U = cp.Variable((nu_, K), name="U")  # = U_ref + dU; the gimbal cone needs it alone
        self.dsigma = cp.Variable(name="dsigma")
        self.nu = cp.Variable((nx, n), name="nu")

        p = self.params = {
            # all intervals' [A_k | B_k | C_k | S_k | d_k] stacked: one parameter to set per iteration
            "dyn": cp.Parameter((n * nx, nx + 2 * nu_ + 2), name="dynamics"),
            "X_ref": cp.Parameter((nx, K), name="X_ref"),
            "U_ref": cp.Parameter((nu_, K), name="U_ref"),
            "sigma_ref": cp.Parameter(name="sigma_ref"),
            "thrust_dir": cp.Parameter((nu_, K), name="thrust_dir"),
            "w_nu": cp.Parameter(nonneg=True, name="w_nu"),
            "w_tr": cp.Parameter(nonneg=True, name="w_tr"),
            "w_sigma": cp.Parameter(nonneg=True, name="w_sigma"),
            "w_reg": cp.Parameter(nonneg=True, name="w_reg"),
            "x_init": cp.Parameter(nx, name="x_init"),
            "v_f": cp.Parameter(3, name="v_f"),
            "m_dry": cp.Parameter(name="m_dry"),
            "T_min": cp.Parameter(name="T_min"),
            "T_max": cp.Parameter(nonneg=True, name="T_max"),
            "cos_delta": cp.Parameter(nonneg=True, name="cos_delta"),
        }
        X = p["X_ref"] + self.dX
        U, dX, dU, dsigma = self.U, self.dX, self.dU, self.dsigma
        self.sigma = p["sigma_ref"] + dsigma
        cons = [
            U == p["U_ref"] + dU,
            # boundary conditions (paper Eq. boundary_conditions2)
            X[:, 0] == p["x_init"],
            X[0:3, -1] == 0,
            X[3:6, -1] == p["v_f"],
            # q_K = (1, 0, 0, 0): only the vector part is imposed. The dynamics preserve |q| = 1,
            # so q0 = 1 follows; imposing it too makes the constraints degenerate (LICQ fails)
            # and SCvx then pays virtual control on q0 forever.
            X[7:10, -1] == 0,
            X[10:13, -1] == 0,
            U[1:3, -1] == 0,
            # state and control constraints (Eqs. state_constraints2, control_constraints2)
            X[13, :] >= p["m_dry"],
            # not in the paper: the vehicle stays above the ground (r_up >= 0) at the nodes;
            # without it a few minimum-time solutions dip below the pad before landing
            X[0, :] >= 0,
            cp.sum(cp.multiply(p["thrust_dir"], U), axis=0) >= p["T_min"],
            cp.norm(U, 2, axis=0) <= p["T_max"],
            p["cos_delta"] * cp.norm(U, 2, axis=0) <= U[0, :],
            self.sigma >= 1e-3,
        ]
        # linearized dynamics (Eq. dynamics1) in deviation form
        D = p["dyn"]
        cA, cB, cC, cS = slice(0, nx), slice(nx, nx + nu_), slice(nx + nu_, nx + 2 * nu_), nx + 2 * nu_
        for k in range(n):
            rows = slice(k * nx, (k + 1) * nx)
            cons.append(dX[:, k + 1] == D[rows, cA] @ dX[:, k] + D[rows, cB] @ dU[:, k] + D[rows, cC] @ dU[:, k + 1]
                        + D[rows, cS] * dsigma + D[rows, cS + 1] + self.nu[:, k])
        penalty = cp.norm1(self.nu)
        if structure.stc_aoa:
            # linearized cSTC h(v, q) <= s (Szmuk et al. 2019): h_ref + H . (dv, dq) <= s
            self.s = cp.Variable(K, nonneg=True, name="s_stc")
            p["H_stc"] = cp.Parameter((7, K), name="H_stc")
            p["h_stc"] = cp.Parameter(K, name="h_stc")
            cons.append(cp.sum(cp.multiply(p["H_stc"], dX[3:10, :]), axis=0) + p["h_stc"] <= self.s)
            penalty = penalty + cp.sum(self.s)
        objective = (dsigma + p["w_nu"] * penalty
                     + p["w_tr"] * (cp.sum_squares(dX) + cp.sum_squares(dU))
                     + p["w_sigma"] * cp.square(dsigma)
                     + p["w_reg"] * (cp.sum_squares(U[1:3, :])))
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        assert self.problem.is_dcp(dpp=True), "subproblem must be DPP"

    # --- parameters -------------------------------------------------------------------
    def set_problem(self, problem: Problem) -> None:
        self._fresh_solver_next = True
        p = self.params
        p["x_init"].value = problem.x0
        p["v_f"].value = np.array(problem.v_f)
        p["m_dry"].value = problem.m_dry
        p["T_min"].value = problem.T_min
        p["T_max"].value = problem.T_max
        p["cos_delta"].value = max(math.cos(math.radians(problem.delta_max_deg)), 0.0)
        self._stc = problem.stc_aoa

    def set_weights(self, w_nu: float, w_tr: float, w_sigma: float, w_reg: float = 0.0) -> None:
        self.params["w_reg"].value = w_reg
        self.params["w_nu"].value = w_nu
        self.params["w_tr"].value = w_tr
        self.params["w_sigma"].value = w_sigma

    def set_iterate(self, X: np.ndarray, U: np.ndarray, sigma: float, disc: Discretization) -> None:
        p = self.params
        p["dyn"].value = np.concatenate([disc.A, disc.B, disc.C, disc.S[:, :, None], disc.defect[:, :, None]],
                                        axis=2).reshape(-1, p["dyn"].shape[1])
        p["X_ref"].value = X
        p["U_ref"].value = U
        p["sigma_ref"].value = sigma
        norms = np.maximum(np.linalg.norm(U, axis=0), 1e-9)
        p["thrust_dir"].value = U / norms
        if self.structure.stc_aoa:
            H, h = stc_linearization(X, self._stc.V_alpha, math.radians(self._stc.alpha_max_deg))
            p["H_stc"].value = H
            p["h_stc"].value = h

    # --- solve ------------------------------------------------------------------------
    # CVXPY keeps the conic solver object between solves and only updates its data (for
    # Clarabel: ~12 % faster). After a failed solve that object can be left unusable (seen:
    # a wild warm start made every later subproblem stop at Clarabel's iteration limit), so
    # the solve after a failure builds a fresh one (warm_start=False), and so does the first
    # subproblem of every SCvx solve (`set_problem`): a result then never depends on what the
    # process solved before (the dataset's fingerprints rely on that).
    _fresh_solver_next = True

    def _solve_once(self, solver: str, options: dict) -> str:
        try:
            with warnings.catch_warnings():  # "may be inaccurate": the status says it, and we act on it
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=SOLVERS[solver], warm_start=not self._fresh_solver_next, **options)
            status = self.problem.status
        except cp.error.SolverError as exc:
            status = f"solver_error: {exc}"
        self._fresh_solver_next = status != cp.OPTIMAL
        return status

    def solve(self, solver: str) -> tuple[str, np.ndarray, np.ndarray, float, np.ndarray]:
        """Solve; returns (cvxpy status, X, U, sigma, nu)."""
        status = self._solve_once(solver, SOLVER_OPTIONS.get(solver, {}))
        if status != cp.OPTIMAL and SOLVER_OPTIONS.get(solver):
            status = self._solve_once(solver, {})  # a fresh solver with its own, more careful defaults
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return status, None, None, math.nan, None
        p = self.params
        X = p["X_ref"].value + self.dX.value
        U = p["U_ref"].value + self.dU.value
        sigma = float(p["sigma_ref"].value + self.dsigma.value)
        return status, X, U, sigma, self.nu.value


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


def stc_linearization(X: np.ndarray, V_alpha: float, alpha_max: float) -> tuple[np.ndarray, np.ndarray]:
    """h and its gradient with respect to (v, q) at every node: H (7, K), h (K)."""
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
    dg_dv = -v / speed[:, None]
    on = (g < 0).astype(float)[:, None]  # triggered
    dh_dv = -on * (dg_dv * c[:, None] + g[:, None] * dc_dv)
    dh_dq = -on * (g[:, None] * dc_dq)
    H = np.hstack([dh_dv, dh_dq]).T
    return H, -np.minimum(g, 0.0) * c
