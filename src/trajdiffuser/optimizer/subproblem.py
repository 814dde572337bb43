"""The convex subproblem of SCvx (paper Eqs. cost_function .. trust_regions) as a CVXPY model.

This is the reference formulation, and the route for ECOS, QOCO and "clarabel-cvxpy"; the
default solver, "clarabel", receives the same problem assembled by conic.py (tests compare).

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

import cvxpy as cp
import numpy as np

from ..layout import N_CONTROL, N_STATE
from ..problem import Problem
from .discretize import Discretization
from .socp import CVXPY_SOLVER_NAMES, Structure, SubproblemSolution, glideslope_cot, stc_linearization, tilt_bound

CVXPY_SOLVERS = dict(zip(CVXPY_SOLVER_NAMES, (cp.CLARABEL, cp.ECOS, "QOCO")))
# Clarabel spends ~40 % of its time in iterative refinement, which this (deviation-form, well
# scaled) subproblem does not need: off by default (13.2 -> 8.4 ms per solve, same iterates on
# the tuning set). A solve that fails without it is retried with Clarabel's defaults.
# ECOS's default tolerances (1e-8, relative) leave node constraint violations ~1e-6, at the
# nonlinear check's limit; tighter ones cost about one interior-point iteration.
SOLVER_OPTIONS: dict[str, dict] = {"clarabel-cvxpy": {"iterative_refinement_enable": False},
                                   "ecos": {"feastol": 1e-10, "abstol": 1e-10, "reltol": 1e-10}}


class Subproblem:
    """One compiled SOCP per structure; `set_problem`, then `set_iterate` + `solve` per iteration.
    Solved by ECOS, QOCO or Clarabel through CVXPY (`CVXPY_SOLVERS`)."""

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
        # mission constraints (optional), second-order cones at every node
        if structure.glideslope:  # |(r_2, r_3)| <= cot(gamma) r_1
            # cot(gamma) r_1 = cot(gamma) r_ref,1 (a parameter of its own: DPP) + cot(gamma) dr_1
            p["cot_glideslope"] = cp.Parameter(nonneg=True, name="cot_glideslope")
            p["glideslope_ref"] = cp.Parameter(K, name="glideslope_ref")
            cons.append(cp.norm(X[1:3, :], 2, axis=0) <= p["glideslope_ref"] + p["cot_glideslope"] * dX[0, :])
        if structure.tilt:  # |(q_2, q_3)| <= sqrt((1 - cos theta_max) / 2)
            p["tilt_bound"] = cp.Parameter(nonneg=True, name="tilt_bound")
            cons.append(cp.norm(X[8:10, :], 2, axis=0) <= p["tilt_bound"])
        if structure.rate:  # |omega| <= omega_max
            p["omega_max"] = cp.Parameter(nonneg=True, name="omega_max")
            cons.append(cp.norm(X[10:13, :], 2, axis=0) <= p["omega_max"])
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
    def set_problem(self, problem: Problem, exact_first: bool = False) -> None:
        """(`exact_first` is for the Clarabel assembly's hard-dynamics variant; this model has
        only the penalized form.)"""
        self._fresh_solver_next = True
        p = self.params
        p["x_init"].value = problem.x0
        p["v_f"].value = np.array(problem.v_f)
        p["m_dry"].value = problem.m_dry
        p["T_min"].value = problem.T_min
        p["T_max"].value = problem.T_max
        p["cos_delta"].value = max(math.cos(math.radians(problem.delta_max_deg)), 0.0)
        self._stc = problem.stc_aoa
        if self.structure.glideslope:
            p["cot_glideslope"].value = glideslope_cot(problem.glideslope_deg)
        if self.structure.tilt:
            p["tilt_bound"].value = tilt_bound(problem.tilt_max_deg)
        if self.structure.rate:
            p["omega_max"].value = math.radians(problem.omega_max_deg)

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
        if self.structure.glideslope:
            p["glideslope_ref"].value = p["cot_glideslope"].value * X[0]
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
                self.problem.solve(solver=CVXPY_SOLVERS[solver], warm_start=not self._fresh_solver_next, **options)
            status = self.problem.status
        except cp.error.SolverError as exc:
            status = f"solver_error: {exc}"
        self._fresh_solver_next = status != cp.OPTIMAL
        return status

    def solve(self, solver: str) -> SubproblemSolution:
        status = self._solve_once(solver, SOLVER_OPTIONS.get(solver, {}))
        if status != cp.OPTIMAL and SOLVER_OPTIONS.get(solver):
            status = self._solve_once(solver, {})  # a fresh solver with its own, more careful defaults
        solver_s = float(self.problem.solver_stats.solve_time or 0.0) if self.problem.solver_stats else 0.0
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return SubproblemSolution.failed(status, solver_s)
        p = self.params
        return SubproblemSolution(
            status=status, X=p["X_ref"].value + self.dX.value, U=p["U_ref"].value + self.dU.value,
            sigma=float(p["sigma_ref"].value + self.dsigma.value), nu=self.nu.value,
            s_stc=self.s.value if self.structure.stc_aoa else np.zeros(0), cost=float(self.problem.value),
            solver_s=solver_s)
