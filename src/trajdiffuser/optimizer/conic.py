"""The SCvx subproblem assembled directly in Clarabel's standard form (the default backend).

It is the same SOCP as the CVXPY model in `subproblem.py`, term for term (see that module's
docstring for the deviation form and the objective); a test solves both on the same iterates
and compares. CVXPY stays the reference and drives ECOS and QOCO. Why Clarabel gets its own
assembly: per subproblem, CVXPY's parameter mapping, validation and unpacking cost ~4-5 ms next
to Clarabel's ~7.5 ms (profiled, docs/journal.md). Here the sparsity patterns are fixed per
structure, each iteration writes the numbers into them with one numpy gather, and Clarabel's
data-update API keeps the KKT system's symbolic factorization between iterations.

Clarabel's form:  minimize 1/2 x'Px + q'x  subject to  Ax + s = b,  s in cones.
Variables x = [dX (14 per node) | dU (3 per node) | dsigma | nu (14 per interval) |
               t >= |nu| | STC slack s (one per node, with the angle-of-attack cSTC) |
               tau >= |U| (one per node)].
`ClarabelSubproblem` (below) also keeps a variant without nu and t, solved whenever the last
solution needed no virtual control: the same solution for half the KKT system.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from ..layout import N_CONTROL, N_STATE
from ..problem import Problem
from .discretize import Discretization
from .socp import Structure, SubproblemSolution, glideslope_cot, stc_linearization, tilt_bound

# The words CVXPY uses for the same outcomes, so that both backends read alike in messages.
_STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
           "AlmostPrimalInfeasible": "infeasible_inaccurate", "DualInfeasible": "unbounded",
           "AlmostDualInfeasible": "unbounded_inaccurate", "MaxIterations": "user_limit", "MaxTime": "user_limit"}
SIGMA_MIN = 1e-3  # the subproblem's lower bound on t_f (as in subproblem.py)


def _settings(fast: bool) -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    # Data updates need the problem as given: no presolve, no dropped structural zeros.
    settings.presolve_enable = False
    settings.input_sparse_dropzeros = False
    # Iterative refinement costs ~40 % of the solve and this well-scaled deviation-form problem
    # does not need it (subproblem.SOLVER_OPTIONS); a failed solve is retried with it on.
    settings.iterative_refinement_enable = not fast
    return settings


class _Pattern:
    """A sparse matrix whose entries are declared once, group by group, in a fixed order.
    `compile` gives the CSC structure and the gather that turns values in declaration order
    into CSC's data order; the entries are never summed (each (row, col) is declared once)."""

    def __init__(self) -> None:
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._values: list[np.ndarray] = []
        self.size = 0

    def add(self, rows, cols, value: float = math.nan) -> slice:
        """Declare entries (rows and cols broadcast together) with a constant value, or NaN
        for entries that the iterate sets; returns their slice in declaration order."""
        rows, cols = np.broadcast_arrays(np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))
        self._rows.append(rows.ravel())
        self._cols.append(cols.ravel())
        self._values.append(np.full(rows.size, value))
        block = slice(self.size, self.size + rows.size)
        self.size += rows.size
        return block

    def values(self) -> np.ndarray:
        return np.concatenate(self._values)

    def compile(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows, cols = np.concatenate(self._rows), np.concatenate(self._cols)
        order = sp.csc_matrix((np.arange(1.0, rows.size + 1), (rows, cols)), shape=shape)
        if order.nnz != rows.size:
            raise AssertionError("a (row, col) entry was declared twice")
        order.sort_indices()
        return order.indices, order.indptr, (order.data - 1).astype(np.intp)


class _Indices:
    """Hands out consecutive indices: constraint rows, or variable columns."""

    def __init__(self) -> None:
        self.count = 0

    def take(self, n: int) -> np.ndarray:
        out = np.arange(self.count, self.count + n)
        self.count += n
        return out


@dataclass(frozen=True)
class _Columns:
    """Where each variable sits in x."""

    X: np.ndarray  # (14, K)
    U: np.ndarray  # (3, K)
    sigma: int
    nu: np.ndarray  # (14, K-1)
    t: np.ndarray  # (14, K-1)
    s: np.ndarray  # (K,), empty without the cSTC
    tau: np.ndarray  # (K,) thrust magnitude bound, tau_k >= |U_k|
    n: int

    @staticmethod
    def of(structure: Structure, virtual_control: bool) -> "_Columns":
        K, n = structure.K, structure.K - 1
        n_vc = n if virtual_control else 0
        columns = _Indices()

        def take(rows: int, nodes: int) -> np.ndarray:  # node-major: one node's entries are contiguous
            return columns.take(rows * nodes).reshape(nodes, rows).T

        X, U, sigma = take(N_STATE, K), take(N_CONTROL, K), int(take(1, 1)[0, 0])
        nu, t = take(N_STATE, n_vc), take(N_STATE, n_vc)
        s = take(1, K if structure.stc_aoa else 0)[0]
        tau = take(1, K)[0]
        return _Columns(X, U, sigma, nu, t, s, tau, columns.count)


# final conditions on the state: r = 0, v = v_f, q's vector part = 0, omega = 0 (subproblem.py)
_FINAL_STATES = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12])


class _Assembly:
    """Clarabel's data and solver for one variant of the subproblem: with virtual control (the
    model's form, always feasible) or without it (the linearized dynamics as equalities)."""

    def __init__(self, structure: Structure, virtual_control: bool = True) -> None:
        self.structure = structure
        self.virtual_control = virtual_control
        self.cols = _Columns.of(structure, virtual_control)
        self.rows: dict[str, np.ndarray] = {}
        A, rows = _Pattern(), _Indices()
        n_zero = self._declare_equalities(A, rows)
        n_nonneg = self._declare_inequalities(A, rows) - n_zero
        self._declare_thrust_cones(A, rows)
        mission_cones = self._declare_mission_cones(A, rows)
        self.n_rows = row = rows.count
        self.A_indices, self.A_indptr, self._A_gather = A.compile((row, self.cols.n))
        self._A_values = A.values()  # NaN where set_problem / set_iterate write
        self.cones = ([clarabel.ZeroConeT(n_zero), clarabel.NonnegativeConeT(n_nonneg)]
                      + [clarabel.SecondOrderConeT(4)] * structure.K + mission_cones)
        c = self.cols
        self.b = np.zeros(row)
        self.q = np.zeros(c.n)
        self.q[c.sigma] = 1.0
        self._P_cols = np.concatenate([c.X.T.ravel(), c.U.T.ravel(), [c.sigma]])  # the diagonal, sorted
        self._P_values = np.zeros(self._P_cols.size)
        K = structure.K  # where the lateral thrust components sit in P's diagonal (w_reg)
        self._P_lateral = N_STATE * K + np.arange(N_CONTROL * K).reshape(K, N_CONTROL)[:, 1:]
        self._cost_constant = 0.0
        self._solver: clarabel.DefaultSolver | None = None

    def _declare_equalities(self, A: _Pattern, rows: _Indices) -> int:
        """The zero cone: boundary conditions and the linearized dynamics. Returns its rows."""
        c, n = self.cols, self.structure.K - 1
        r = self.rows
        r["init"] = rows.take(N_STATE)
        A.add(r["init"], c.X[:, 0], 1.0)
        r["final"] = rows.take(_FINAL_STATES.size + 2)
        A.add(r["final"], np.concatenate([c.X[_FINAL_STATES, -1], c.U[1:3, -1]]), 1.0)
        r["dyn"] = dyn = rows.take(N_STATE * n).reshape(n, N_STATE)  # dyn[k, i]: state i of interval k
        A.add(dyn, c.X[:, 1:].T, 1.0)  # + dx_{k+1}
        self._A_dyn = A.add(dyn[:, :, None], c.X[:, :-1].T[:, None, :])  # - A_k dx_k
        self._B_dyn = A.add(dyn[:, :, None], c.U[:, :-1].T[:, None, :])  # - B_k du_k
        self._C_dyn = A.add(dyn[:, :, None], c.U[:, 1:].T[:, None, :])  # - C_k du_{k+1}
        self._S_dyn = A.add(dyn, c.sigma)  # - S_k dsigma
        if self.virtual_control:
            A.add(dyn, c.nu.T, -1.0)  # - nu_k
        return rows.count

    def _declare_inequalities(self, A: _Pattern, rows: _Indices) -> int:
        """The nonnegative cone (Ax <= b). Returns the rows used so far."""
        c, K, r = self.cols, self.structure.K, self.rows
        r["mass"], r["ground"], r["tmin"] = rows.take(K), rows.take(K), rows.take(K)
        A.add(r["mass"], c.X[13], -1.0)
        A.add(r["ground"], c.X[0], -1.0)
        self._tmin = A.add(r["tmin"][:, None], c.U.T)  # -d_k . du_k <= d_k . U_ref,k - T_min
        r["sigma"] = rows.take(1)
        A.add(r["sigma"], c.sigma, -1.0)
        if self.virtual_control:  # +-nu - t <= 0, in nu's order
            for sign in (1.0, -1.0):
                r_nu = rows.take(c.nu.size)
                A.add(r_nu, c.nu.T.ravel(), sign)
                A.add(r_nu, c.t.T.ravel(), -1.0)
        if self.structure.stc_aoa:  # h_ref + H . (dv, dq) <= s,  s >= 0
            r["stc"], r_s = rows.take(K), rows.take(K)
            self._stc = A.add(r["stc"][:, None], c.X[3:10].T)
            A.add(r["stc"], c.s, -1.0)
            A.add(r_s, c.s, -1.0)
        # thrust magnitude tau_k >= |U_k| (a cone per node, below), then tau_k <= T_max and
        # cos(delta) tau_k <= U_k,1 here: one cone instead of two measured 27 vs 31
        # interior-point iterations (CVXPY finds the same form)
        r["tmax"], r["gimbal"] = rows.take(K), rows.take(K)
        A.add(r["tmax"], c.tau, 1.0)
        self._gimbal = A.add(r["gimbal"], c.tau)  # + cos(delta) tau_k
        A.add(r["gimbal"], c.U[0], -1.0)  # - du_k,1 <= U_ref,k,1
        return rows.count

    def _declare_thrust_cones(self, A: _Pattern, rows: _Indices) -> None:
        """(tau_k, U_ref,k + du_k) in the second-order cone, one per node."""
        c, K = self.cols, self.structure.K
        self.rows["thrust"] = thrust = rows.take(4 * K).reshape(K, 4)
        A.add(thrust[:, 0], c.tau, -1.0)
        A.add(thrust[:, 1:], c.U.T, -1.0)

    def _declare_mission_cones(self, A: _Pattern, rows: _Indices) -> list:
        """The optional mission constraints, a second-order cone per node each, in this order:
        glide slope (cot(gamma) r_1, r_2, r_3), tilt (bound, q_2, q_3), rate (omega_max, omega);
        each row reads b - A dx = the reference's entry plus the step."""
        c, K, s = self.cols, self.structure.K, self.structure
        cones: list = []
        if s.glideslope:
            self.rows["glideslope"] = g = rows.take(3 * K).reshape(K, 3)
            self._glideslope = A.add(g[:, 0], c.X[0])  # - cot(gamma) dr_1 (set_problem)
            A.add(g[:, 1:], c.X[1:3].T, -1.0)
            cones += [clarabel.SecondOrderConeT(3)] * K
        if s.tilt:
            self.rows["tilt"] = t = rows.take(3 * K).reshape(K, 3)  # row 0: the constant bound
            A.add(t[:, 1:], c.X[8:10].T, -1.0)
            cones += [clarabel.SecondOrderConeT(3)] * K
        if s.rate:
            self.rows["rate"] = w = rows.take(4 * K).reshape(K, 4)  # row 0: the constant bound
            A.add(w[:, 1:], c.X[10:13].T, -1.0)
            cones += [clarabel.SecondOrderConeT(4)] * K
        return cones

    # --- parameters ---------------------------------------------------------------------
    def set_problem(self, problem: Problem) -> None:
        self._solver = None  # each SCvx solve starts from a fresh solver: results never depend on history
        self._problem = problem
        self._x_init = problem.x0
        self._final_target = np.zeros(N_STATE)
        self._final_target[3:6] = problem.v_f
        self._A_values[self._gimbal] = max(math.cos(math.radians(problem.delta_max_deg)), 0.0)
        self.b[self.rows["tmax"]] = problem.T_max
        self._stc_params = problem.stc_aoa
        if self.structure.glideslope:
            self._cot_glideslope = glideslope_cot(problem.glideslope_deg)
            self._A_values[self._glideslope] = -self._cot_glideslope
        if self.structure.tilt:
            self.b[self.rows["tilt"][:, 0]] = tilt_bound(problem.tilt_max_deg)
        if self.structure.rate:
            self.b[self.rows["rate"][:, 0]] = math.radians(problem.omega_max_deg)

    def set_weights(self, w_nu: float, w_tr: float, w_sigma: float, w_reg: float = 0.0) -> None:
        c = self.cols
        self.q[c.t] = w_nu
        self.q[c.s] = w_nu
        P = np.full(self._P_cols.size, 2.0 * w_tr)
        P[-1] = 2.0 * w_sigma
        P[self._P_lateral] += 2.0 * w_reg
        self._P_values = P
        self._w_reg = w_reg

    def set_iterate(self, X: np.ndarray, U: np.ndarray, sigma: float, disc: Discretization) -> None:
        self._X_ref, self._U_ref, self._sigma_ref = X, U, sigma
        values, b, r, p = self._A_values, self.b, self.rows, self._problem
        values[self._A_dyn] = -disc.A.ravel()
        values[self._B_dyn] = -disc.B.ravel()
        values[self._C_dyn] = -disc.C.ravel()
        values[self._S_dyn] = -disc.S.ravel()
        direction = U / np.maximum(np.linalg.norm(U, axis=0), 1e-9)
        values[self._tmin] = -direction.T.ravel()

        b[r["init"]] = self._x_init - X[:, 0]
        b[r["final"]] = np.concatenate([self._final_target[_FINAL_STATES] - X[_FINAL_STATES, -1], -U[1:3, -1]])
        b[r["dyn"].ravel()] = disc.defect.ravel()
        b[r["mass"]] = X[13] - p.m_dry
        b[r["ground"]] = X[0]
        b[r["tmin"]] = np.sum(direction * U, axis=0) - p.T_min
        b[r["sigma"]] = sigma - SIGMA_MIN
        b[r["gimbal"]] = U[0]
        b[r["thrust"][:, 1:]] = U.T
        if self.structure.glideslope:
            b[r["glideslope"][:, 0]] = self._cot_glideslope * X[0]
            b[r["glideslope"][:, 1:]] = X[1:3].T
        if self.structure.tilt:
            b[r["tilt"][:, 1:]] = X[8:10].T
        if self.structure.rate:
            b[r["rate"][:, 1:]] = X[10:13].T
        if self.structure.stc_aoa:
            stc = self._stc_params
            H, h = stc_linearization(X, stc.V_alpha, math.radians(stc.alpha_max_deg))
            values[self._stc] = H.T.ravel()
            b[r["stc"]] = -h
        # the thrust regularization w_reg |U_lat|^2 = w_reg |U_ref,lat + dU_lat|^2
        lateral = self.cols.U[1:3]
        self.q[lateral] = 2.0 * self._w_reg * U[1:3]
        self._cost_constant = self._w_reg * float(np.sum(U[1:3] ** 2))

    # --- solve --------------------------------------------------------------------------
    def _matrices(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        nvar = self.cols.n
        P = sp.csc_matrix((self._P_values, self._P_cols, np.searchsorted(self._P_cols, np.arange(nvar + 1))),
                          shape=(nvar, nvar))
        A = sp.csc_matrix((self._A_values[self._A_gather], self.A_indices, self.A_indptr), shape=(self.n_rows, nvar))
        return P, A

    def _solve_once(self, fast: bool):
        """One Clarabel solve; returns (status, result, seconds inside Clarabel: set-up or data
        update, and solve; its own `solve_time` also counts part of the set-up)."""
        if self._solver is None or not fast:
            P, A = self._matrices()
            t0 = time.perf_counter()
            solver = clarabel.DefaultSolver(P, self.q, A, self.b, self.cones, _settings(fast))
        else:
            solver = self._solver
            A_values = self._A_values[self._A_gather]
            t0 = time.perf_counter()
            solver.update(P=self._P_values, q=self.q, A=A_values, b=self.b)
        result = solver.solve()
        seconds = time.perf_counter() - t0
        status = _STATUS.get(str(result.status), f"solver_error: Clarabel {result.status}")
        # keep the solver for the next iterate only after a clean solve (a failed one can leave
        # its internal state unusable; subproblem.py saw that with CVXPY's cached solver)
        self._solver = solver if (fast and status == "optimal") else None
        return status, result, seconds

    def solve(self, retry: bool = True) -> SubproblemSolution:
        """Solve; a solve that is not clean is retried with Clarabel's careful defaults
        (`retry`), and only a clean one is accepted without it."""
        status, result, seconds = self._solve_once(fast=True)
        if status != "optimal" and retry:
            status, result, more = self._solve_once(fast=False)
            seconds += more
        if status not in (("optimal", "optimal_inaccurate") if retry else ("optimal",)):
            return SubproblemSolution.failed(status, seconds)
        x, c = np.asarray(result.x), self.cols
        nu = x[c.nu] if self.virtual_control else np.zeros((N_STATE, self.structure.K - 1))
        return SubproblemSolution(
            status=status, X=self._X_ref + x[c.X], U=self._U_ref + x[c.U], sigma=float(self._sigma_ref + x[c.sigma]),
            nu=nu, s_stc=x[c.s], cost=float(result.obj_val) + self._cost_constant, solver_s=seconds)


# Below this the virtual control counts as none (solutions that need none carry ~1e-13).
NO_VIRTUAL_CONTROL = 1e-8


class ClarabelSubproblem:
    """The interface of `subproblem.Subproblem`, solved by Clarabel without CVXPY.

    The L1 penalty on the virtual control is exact: whenever the linearized dynamics can be
    met without virtual control, the penalized subproblem's solution uses none and equals the
    solution with the dynamics as hard equalities. That variant is less than half the size
    (no nu, no |nu| epigraph: 1,900 -> 840 KKT rows at K = 20) and takes ~12 instead of ~22
    interior-point iterations. So once a solution needs no virtual control, the next iterate
    is solved without it; if that is infeasible (or not clean), the penalized form is solved
    as before. The first subproblem of a cold solve is the penalized one (the straight-line
    guess always needs virtual control); a warm start may ask to try the exact form first
    (`set_problem(..., exact_first=True)`): the first subproblem about a good guess
    usually needs none."""

    def __init__(self, structure: Structure) -> None:
        self.structure = structure
        self._penalized = _Assembly(structure, virtual_control=True)
        self._exact = _Assembly(structure, virtual_control=False)
        self._try_exact = False

    def set_problem(self, problem: Problem, exact_first: bool = False) -> None:
        self._penalized.set_problem(problem)
        self._exact.set_problem(problem)
        self._try_exact = exact_first

    def set_weights(self, w_nu: float, w_tr: float, w_sigma: float, w_reg: float = 0.0) -> None:
        self._penalized.set_weights(w_nu, w_tr, w_sigma, w_reg)
        self._exact.set_weights(w_nu, w_tr, w_sigma, w_reg)

    def set_iterate(self, X: np.ndarray, U: np.ndarray, sigma: float, disc: Discretization) -> None:
        self._iterate = (X, U, sigma, disc)  # written into the variant that solve() uses

    def solve(self, solver: str = "clarabel") -> SubproblemSolution:
        spent = 0.0
        if self._try_exact:
            self._exact.set_iterate(*self._iterate)
            sol = self._exact.solve(retry=False)
            if sol.solved:
                return sol
            spent = sol.solver_s
        self._penalized.set_iterate(*self._iterate)
        sol = self._penalized.solve()
        self._try_exact = sol.solved and float(np.abs(sol.nu).max()) <= NO_VIRTUAL_CONTROL
        return dataclasses.replace(sol, solver_s=sol.solver_s + spent)
