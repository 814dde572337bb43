"""Successive convexification (SCvx) for the free-final-time 6-DoF landing problem.

`solve(problem, warm_start=None, settings=...)` returns a `SolveResult` with the status, the
trajectory, the per-iteration history and the time split. A result only says `converged` if it
passed the independent nonlinear check of `check.py`.

Each iteration linearizes about the current iterate, solves the convex subproblem and takes
its solution (the paper's penalized trust region). The proximal trust-region weight w_tr (a
large weight is a small region) adapts to the iterates:
  * two consecutive steps that point the same way (cosine > cos_grow) mean the iterate is
    crawling along a valley of t_f: the region grows (w_tr / w_tr_factor);
  * steps that zigzag (cosine < cos_shrink) mean the linearization is trusted too far, and so
    does a step whose actual decrease of the nonlinear penalized cost
        J = t_f + w_merit (|defects|_1 + |STC violation|_1)
    is far below its predicted decrease (ratio rho < rho_shrink): the region shrinks.
Small weights give nearly Newton-like steps (the subproblem's cones carry the curvature), so
SCvx runs on to a stationary point instead of freezing the iterate (the earlier geometric
growth of w_tr did that, 6-9 % above the stationary t_f). Steps are never rejected: with the
L1 merit function a rejection test (Mao et al.'s ratio test) also rejects the good, nearly
Newton steps near the solution (the Maratos effect) and was measured to cost iterations and
convergences (docs/journal.md). After freeze_after iterations the paper's rule takes over
(w_tr grows by w_tr_growth per iteration), so that the few problems that keep zigzagging still
end, at a frozen point. Such a point can lie above the stationary t_f (by up to ~5e-3 s
measured), so a solve that converged under the freeze is polished: SCvx restarts from it with
a fresh, moderate trust region for at most polish_iterations iterations, and the polished
result is kept if it converges (nonlinear check included) to a lower t_f.

Opt-in (`reset_w_tr_feasible`, off by default): once a subproblem first needs no virtual
control, w_tr restarts at the run's first weight (if it is above it). The zigzags of the first,
infeasible iterations (steps of 1-4 while the virtual control is bought off) double w_tr to
~0.02-0.4 by then, and the cosine rule then spends ~5-8 iterations halving it back down along
the valley of t_f. Measured on cold solves (docs/solver.md): median iterations 16 -> 15
(seed 0's 50), 17 -> 15 and 18 -> 15 (seed 20261219's 0-59 and 60-159), mean -8 to -16 %, the
same problems converge, fewer run past freeze_after; but 13 of 170 t_f differ by > 1e-4
relative, all on solves that ran past freeze_after in one of the two runs (frozen points move):
10 lower, 3 higher, seed 0 problem 3 by +1.4 % (6.691 against the 6.5995 of the default and of
ECOS). That misses the >= 95 %-same-t_f bar, so it stays off.

Stopping rule (all at once, after a subproblem solve):
  * virtual control   max |nu| (and STC slack)                 <= nu_tol     (1e-6)
  * stationarity      |t_f change| of the step                  <= opt_tol    (1e-5)
  * nonlinear defect  max |x_k propagated - x_{k+1}|           <= defect_tol (1e-6)
  * with the STC      its nonlinear h at every node             <= nu_tol     (the slack bounds
                      only the linearized h; the nonlinear check would refuse the iterate)
The defect is computed by the discretization about the new iterate, which the next iteration
needs anyway, so the test costs nothing extra. (The step itself is not tested: along the flat
valleys the attitude profile keeps drifting by ~1e-3 long after t_f has settled.)
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..dynamics import Vehicle
from ..errors import GuessError, UserError
from ..jsonio import finite_or_none as _num
from ..layout import CONTROL, M_ROW, N_CONTROL, N_STATE, Q, R, ROW_NAMES, V, Trajectory, join
from ..problem import Problem
from ..threads import limited
from .check import CheckReport, check_solution
from .discretize import DEFAULT_SUBSTEPS, Discretization, discretize, propagate_intervals
from .conic import ClarabelSubproblem
from .socp import SOLVERS, Structure, stc_value

STATUSES = ("converged", "infeasible", "max_iterations", "solver_error", "time_limit")


@dataclass(frozen=True)
class Settings:
    """SCvx settings; the defaults are the tuned ones reported in docs/journal.md."""

    solver: str = "clarabel"  # clarabel | ecos | qoco
    max_iterations: int = 50
    w_nu: float = 1e3  # virtual-control (and STC-slack) L1 weight in the subproblem
    w_tr: float = 0.003  # proximal trust-region weight on |dz_k|^2 at the first iteration
    w_tr_warm: float = 3e-4  # ... when warm-started (a good guess affords a larger first step)
    w_tr_min: float = 1e-4
    w_tr_max: float = 1e4
    w_tr_factor: float = 2.0  # the region grows / shrinks by dividing / multiplying w_tr by this
    cos_grow: float = 0.3  # consecutive steps more aligned than this: grow the region
    cos_shrink: float = -0.1  # less aligned than this (a zigzag): shrink it
    rho_shrink: float = -2.0  # actual / predicted decrease of J below this: shrink it
    reset_w_tr_feasible: bool = False  # w_tr restarts once the virtual control first vanishes (opt-in: docstring)
    w_merit: float = 10.0  # defect weight in J (above the dynamics multipliers, ~3 here)
    freeze_after: int = 25  # after this many iterations w_tr grows by w_tr_growth per iteration ...
    w_tr_growth: float = 1.6  # ... (the paper's w_Delta^i), so that every solve ends
    w_sigma_ratio: float = 1.0  # proximal weight on (t_f - t_f,ref)^2, relative to w_tr
    w_reg: float = 0.0  # optional regularization weight on |T_lateral|^2 (smoother thrust)
    warm_exact_first: bool = True  # warm start: try the first subproblem without virtual control
    polish_iterations: int = 25  # a solve that converged under the freeze restarts from its point for
    polish_w_tr: float = 1e-2  # ... at most this many iterations with this first weight (0: off)
    nu_tol: float = 1e-6
    opt_tol: float = 1e-5  # stationarity: |t_f change| of the last step, seconds
    defect_tol: float = 1e-6
    substeps: int = DEFAULT_SUBSTEPS  # RK4 steps per interval in the discretization
    check: bool = True  # run the independent nonlinear check on convergence
    time_limit_s: float | None = None  # stop with status time_limit once a solve has run this long

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise UserError(f"solver '{self.solver}' is not known (allowed: {', '.join(SOLVERS)})")
        if self.max_iterations < 1:
            raise UserError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.polish_iterations < 0 or not self.polish_w_tr > 0:
            raise UserError(f"polish_iterations must be >= 0 (0: off) and polish_w_tr > 0, got "
                            f"{self.polish_iterations} and {self.polish_w_tr}")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise UserError(f"time_limit_s must be > 0 seconds or None, got {self.time_limit_s}")


@dataclass(frozen=True)
class Iteration:
    iteration: int
    t_f: float  # sigma after this iteration
    cost: float  # subproblem objective
    nu_norm: float  # max |nu| (and STC slack)
    step: float  # max |z - z_ref| and |dt_f|
    defect: float  # nonlinear defect of the new iterate
    w_tr: float  # trust-region weight used
    rho: float  # actual / predicted decrease of the penalized cost J (0 where nothing was predicted)
    solver_s: float  # time inside the conic solver
    subproblem_s: float  # time to set up, solve and read the subproblem (with CVXPY: its mapping, unpacking)
    discretize_s: float


@dataclass
class SolveResult:
    status: str
    converged: bool
    iterations: int
    t_f: float
    trajectory: Trajectory | None
    reason: str = ""
    history: list[Iteration] = field(default_factory=list)
    time_discretize_s: float = 0.0
    time_solve_s: float = 0.0  # setting up and solving the subproblems (conic solver, and CVXPY where used)
    time_check_s: float = 0.0
    time_other_s: float = 0.0
    wall_s: float = 0.0
    check: CheckReport | None = None
    solver: str = "clarabel"
    warm_start: bool = False
    polished: bool = False  # the frozen point was restarted and the restart reached a lower t_f

    @property
    def m_final(self) -> float:
        return float(self.trajectory.z[M_ROW, -1]) if self.trajectory is not None else math.nan

    def summary(self) -> dict:
        """A JSON-friendly summary (no arrays)."""
        return {
            "status": self.status, "converged": self.converged, "iterations": self.iterations,
            "t_f": _num(self.t_f), "m_final": _num(self.m_final), "wall_s": self.wall_s,
            "reason": self.reason, "solver": self.solver, "warm_start": self.warm_start, "polished": self.polished,
            "time_split_s": {"discretize": self.time_discretize_s, "solve": self.time_solve_s,
                             "check": self.time_check_s, "other": self.time_other_s},
            "check": self.check.to_dict() if self.check else None,
            "history": [asdict(h) for h in self.history],
        }


@functools.lru_cache(maxsize=8)
def get_subproblem(structure: Structure, solver: str = "clarabel"):
    """The subproblem for a structure and solver, built once per process and reused:
    Clarabel's own assembly for "clarabel", else a compiled CVXPY model. Each CVXPY solver
    gets its own model: CVXPY keeps the solving chain of the last solver only, so solvers
    that took turns on one model would recompile it (~0.5 s) at every switch."""
    return ClarabelSubproblem(structure) if solver == "clarabel" else _cvxpy_subproblem(structure, solver)


@functools.lru_cache(maxsize=8)
def _cvxpy_subproblem(structure: Structure, solver: str):
    """`solver` is only the cache key: one compiled model per (structure, solver). CVXPY and
    the ECOS / QOCO solvers are the optional extra `solvers`: missing, they are a UserError."""
    _require_solver_modules(solver)
    from .subproblem import Subproblem  # imports CVXPY (~1 s), only when a solver needs it

    return Subproblem(structure)


# the modules a CVXPY-route solver needs beyond the core dependencies (Clarabel is one of those)
_SOLVER_MODULES = {"clarabel-cvxpy": ("cvxpy",), "ecos": ("cvxpy", "ecos"), "qoco": ("cvxpy", "qoco")}
SOLVERS_EXTRA_HINT = "pip install 'trajdiffuser[solvers]'"


def _require_solver_modules(solver: str) -> None:
    import importlib

    for module in _SOLVER_MODULES.get(solver, ()):
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise UserError(f"solver {solver!r} needs {module} (the optional extra 'solvers'): "
                            f"{SOLVERS_EXTRA_HINT}, or use the default solver 'clarabel'") from e


def prepare(problem: Problem, settings: Settings = Settings()) -> None:
    """Do the once-per-process work that the first solve of this problem's structure would
    otherwise include, so that a later solve times only itself: build its convex subproblem
    (Clarabel's own assembly: a few ms; the CVXPY model of the other solvers: import and
    compile, ~2 s), load the compiled kernels (numba's cache) and set up the first conic
    solve and the check's integrator. Costs one SCvx iteration and one check after that."""
    if problem.infeasibility_reason() is not None:
        return
    solve(problem, settings=dataclasses.replace(settings, max_iterations=1, check=False, time_limit_s=None))
    guess = cold_start(problem)
    check_solution(problem, guess.z, guess.t_f)
    propagate_intervals(np.array(guess.x), np.array(guess.u), guess.t_f, Vehicle.from_problem(problem),
                        settings.substeps)


def cold_start(problem: Problem) -> Trajectory:
    """Szmuk & Acikmese's initialization: straight lines in r, v, m; identity attitude; zero
    rate; thrust balancing gravity (T = -m g along body e1); t_f = t_f_guess."""
    K = problem.K
    a = np.linspace(0.0, 1.0, K)  # 0 at start, 1 at end
    X = np.zeros((N_STATE, K))
    X[R] = np.outer(np.asarray(problem.r0), 1 - a)
    X[V] = np.outer(np.asarray(problem.v0), 1 - a) + np.outer(np.asarray(problem.v_f), a)
    X[Q.start] = 1.0  # the scalar part: the identity quaternion
    X[M_ROW] = (1 - a) * problem.m_wet + a * problem.m_dry
    U = np.zeros((N_CONTROL, K))
    U[0] = X[M_ROW] * float(np.linalg.norm(problem.g))  # along body e1
    return Trajectory(join(X, U), problem.t_f_guess)


@limited()  # small BLAS work: one thread, never spinning against other processes (threads.py)
def solve(problem: Problem, warm_start: Trajectory | tuple | None = None,
          settings: Settings = Settings()) -> SolveResult:
    """Solve the landing problem by SCvx from a cold start or from `warm_start` (a Trajectory
    or a pair (z 17 x K, t_f)), and polish a point that converged under the freeze (see the
    module docstring)."""
    if not isinstance(problem, Problem):
        raise TypeError(f"solve: problem must be a Problem (Problem.load, Problem.from_dict), "
                        f"got {type(problem).__name__}")
    if isinstance(warm_start, (tuple, list)) and len(warm_start) == 2:
        warm_start = Trajectory(*warm_start)
    elif warm_start is not None and not isinstance(warm_start, Trajectory):
        raise TypeError(f"solve: warm_start must be a Trajectory, a pair (z, t_f) or None, "
                        f"got {type(warm_start).__name__}")
    if not isinstance(settings, Settings):
        raise TypeError(f"solve: settings must be an optimizer Settings, got {type(settings).__name__}")
    result = _scvx(problem, warm_start, settings)
    # the weight of iteration i comes from the update after i - 1, frozen once i - 1 > freeze_after
    froze = result.iterations >= settings.freeze_after + 2
    if result.converged and froze and settings.polish_iterations > 0:
        result = _polish(problem, result, settings)
    return result


def _polish(problem: Problem, frozen: SolveResult, settings: Settings) -> SolveResult:
    """Restart from a frozen converged point; keep the restart only if it converges lower.
    The result counts the iterations and time of both runs either way."""
    restart = _scvx(problem, frozen.trajectory, dataclasses.replace(
        settings, w_tr_warm=settings.polish_w_tr, max_iterations=settings.polish_iterations))
    better = restart.converged and restart.t_f < frozen.t_f
    kept = restart if better else frozen
    return dataclasses.replace(
        kept, iterations=frozen.iterations + restart.iterations, history=frozen.history + restart.history,
        time_discretize_s=frozen.time_discretize_s + restart.time_discretize_s,
        time_solve_s=frozen.time_solve_s + restart.time_solve_s, time_check_s=frozen.time_check_s + restart.time_check_s,
        time_other_s=frozen.time_other_s + restart.time_other_s, wall_s=frozen.wall_s + restart.wall_s,
        warm_start=frozen.warm_start, polished=better)


def _scvx(problem: Problem, warm_start: Trajectory | None, settings: Settings) -> SolveResult:
    """One SCvx run from the cold start or from `warm_start`."""
    t_start = time.perf_counter()
    reason = problem.infeasibility_reason()
    if reason is not None:
        return SolveResult("infeasible", False, 0, math.nan, None, reason=reason, solver=settings.solver,
                           wall_s=time.perf_counter() - t_start, warm_start=warm_start is not None)
    guess = cold_start(problem) if warm_start is None else _fit_guess(problem, warm_start)
    sub = get_subproblem(Structure.of(problem), settings.solver)
    sub.set_problem(problem, exact_first=warm_start is not None and settings.warm_exact_first)

    ev = _Evaluator(problem, Vehicle.from_problem(problem), settings)
    cur = ev(np.array(guess.x), np.array(guess.u), guess.t_f)
    history: list[Iteration] = []
    w_tr = w_first = settings.w_tr if warm_start is None else settings.w_tr_warm
    prev_step = None
    feasible_seen = False  # has a subproblem needed no virtual control yet (reset_w_tr_feasible)
    status, why = "max_iterations", f"not converged in {settings.max_iterations} iterations"
    for it in range(1, settings.max_iterations + 1):
        if not _finite(cur.disc):  # a wild guess or iterate overflowed the dynamics
            status, why = "solver_error", (f"the linearization about iterate {it - 1} is not finite (the guess or "
                                           f"an iterate is far outside the flight envelope)")
            break
        sub.set_weights(settings.w_nu, w_tr, w_tr * settings.w_sigma_ratio, settings.w_reg)
        sub.set_iterate(cur.X, cur.U, cur.sigma, cur.disc)
        t0 = time.perf_counter()
        sol = sub.solve(settings.solver)
        dt_solve = time.perf_counter() - t0
        ev.t_solve += dt_solve
        if not sol.solved:
            status, why = "solver_error", f"subproblem {it}: {sol.status}"
            break
        Xn, Un, sn, nu = sol.X, sol.U, sol.sigma, sol.nu
        s_stc = np.abs(sol.s_stc)
        slack = float(max(np.abs(nu).max(), s_stc.max(initial=0.0)))
        model = sn + settings.w_merit * (np.abs(nu).sum() + s_stc.sum())  # L: J as the subproblem predicts it
        new = ev(Xn, Un, sn)
        rho = _ratio(cur.J - new.J, cur.J - model)
        step = np.concatenate([(Xn - cur.X).ravel(), (Un - cur.U).ravel(), [sn - cur.sigma]])
        d_sigma = abs(sn - cur.sigma)
        size = float(max(np.abs(Xn - cur.X).max(), np.abs(Un - cur.U).max() / problem.T_max, d_sigma))
        history.append(Iteration(it, sn, sol.cost, slack, size, new.defect, w_tr, rho, sol.solver_s, dt_solve,
                                 new.discretize_s))
        cur = new
        if (slack <= settings.nu_tol and d_sigma <= settings.opt_tol and new.defect <= settings.defect_tol
                and new.stc_violation <= settings.nu_tol):
            status, why = "converged", ""
            break
        if settings.time_limit_s is not None and time.perf_counter() - t_start > settings.time_limit_s:
            status, why = "time_limit", f"stopped after {it} iterations: time limit {settings.time_limit_s:g} s"
            break
        w_tr = _next_weight(w_tr, it, _cosine(step, prev_step), rho, settings)
        if slack <= settings.nu_tol and not feasible_seen:
            feasible_seen = True
            if settings.reset_w_tr_feasible:  # the weight the wild steps built up says nothing about the next ones
                w_tr = min(w_tr, w_first)
        prev_step = step

    X, U, sigma = cur.X, cur.U, cur.sigma
    if status == "max_iterations" and history and history[-1].nu_norm > settings.nu_tol:
        why += "; " + _diagnose_virtual_control(nu, X)  # nu: the last subproblem's
    if status == "converged":
        U = _clip_thrust(U, problem)
    traj = Trajectory(join(X, U), sigma) if np.all(np.isfinite(X)) and sigma > 0 else None
    report, t_check = None, 0.0
    if status == "converged" and settings.check:
        t0 = time.perf_counter()
        report = check_solution(problem, traj.z, traj.t_f)
        t_check = time.perf_counter() - t0
        if not report.passed:
            status = "max_iterations"
            why = (f"converged iterate failed the nonlinear check (terminal position error "
                   f"{report.terminal_position_error:.2e}, velocity {report.terminal_velocity_error:.2e}, "
                   f"constraint violation {report.max_constraint_violation:.2e})")
    wall = time.perf_counter() - t_start
    t_disc, t_solve = ev.t_disc, ev.t_solve
    return SolveResult(
        status=status, converged=status == "converged", iterations=len(history),
        t_f=sigma if traj is not None else math.nan, trajectory=traj, reason=why, history=history,
        time_discretize_s=t_disc, time_solve_s=t_solve, time_check_s=t_check,
        time_other_s=max(wall - t_disc - t_solve - t_check, 0.0), wall_s=wall, check=report,
        solver=settings.solver, warm_start=warm_start is not None)


def _diagnose_virtual_control(nu: np.ndarray, X: np.ndarray) -> str:
    """Where the last subproblem still needed virtual control, in words.

    Measured on the cold solves that do not converge (docs/journal.md): the virtual control
    sits on the quaternion's scalar part in the first interval. It inflates |q|, and the
    dynamics rotate the thrust by C(q), which scales with |q|^2: the subproblem buys thrust
    beyond T_max. Such problems converge with ~15 % more T_max: they are most likely
    infeasible (the vehicle cannot stop in time), not a solver failure."""
    state, interval = np.unravel_index(int(np.abs(nu).argmax()), nu.shape)
    text = (f"the dynamics still need virtual control {abs(nu[state, interval]):.1e} on {ROW_NAMES[state]} "
            f"in interval {interval + 1}")
    q_norm2 = float(np.max(np.sum(X[Q] ** 2, axis=0)))
    if Q.start <= state < Q.stop and q_norm2 > 1.0 + 1e-3:
        text += (f" (it inflates |q|^2 to {q_norm2:.3f}, i.e. {100 * (q_norm2 - 1):.0f} % more thrust than T_max: "
                 f"the problem is likely infeasible)")
    return text


def _clip_thrust(U: np.ndarray, problem: Problem) -> np.ndarray:
    """Scale each node's thrust into [T_min, T_max]. Interior-point solvers meet the cones only
    to their tolerance (ECOS: ~3e-6 over T_max here); the nonlinear check that follows
    verifies the dynamics with the clipped thrust."""
    norm = np.maximum(np.linalg.norm(U, axis=0), 1e-12)
    return U * (np.clip(norm, problem.T_min, problem.T_max) / norm)


@dataclass(frozen=True)
class _Iterate:
    """An iterate with its discretization (which the next subproblem needs) and its J."""
    X: np.ndarray
    U: np.ndarray
    sigma: float
    disc: Discretization
    defect: float  # max |defect|
    J: float  # t_f + w_merit (|defects|_1 + |STC violation|_1)
    discretize_s: float
    stc_violation: float = 0.0  # max STC violation h at the nodes (0 without the STC)


class _Evaluator:
    """Discretizes iterates and evaluates J; accumulates the discretization and solve times."""

    def __init__(self, problem: Problem, veh: Vehicle, settings: Settings) -> None:
        self.problem, self.veh, self.settings = problem, veh, settings
        self.t_disc = self.t_solve = 0.0

    def __call__(self, X: np.ndarray, U: np.ndarray, sigma: float) -> _Iterate:
        t0 = time.perf_counter()
        disc = discretize(X, U, sigma, self.veh, self.settings.substeps)
        dt = time.perf_counter() - t0
        self.t_disc += dt
        violation = float(np.abs(disc.defect).sum())
        stc, stc_max = self.problem.stc_aoa, 0.0
        if stc is not None:
            h = np.maximum(stc_value(X, stc.V_alpha, math.radians(stc.alpha_max_deg)), 0.0)
            violation += float(h.sum())
            stc_max = float(h.max())
        J = sigma + self.settings.w_merit * violation
        return _Iterate(X, U, sigma, disc, float(np.abs(disc.defect).max()), J if math.isfinite(J) else math.inf, dt,
                        stc_max)


def _ratio(actual: float, predicted: float) -> float:
    """Actual / predicted decrease of J; 0 (no information) where nothing was predicted (a
    guess outside the convex constraints) or J overflowed."""
    if not predicted > 0 or not math.isfinite(actual):
        return 0.0
    return float(np.clip(actual / predicted, -1e6, 1e6))


def _cosine(a: np.ndarray, b: np.ndarray | None) -> float | None:
    if b is None:
        return None
    norm = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(a @ b) / norm if norm > 0 else 0.0


def _next_weight(w: float, it: int, cosine: float | None, rho: float, settings: Settings) -> float:
    """The trust-region update (see the module docstring)."""
    if it > settings.freeze_after:
        w *= settings.w_tr_growth
    elif cosine is not None and (cosine < settings.cos_shrink or rho < settings.rho_shrink):
        w *= settings.w_tr_factor
    elif cosine is not None and cosine > settings.cos_grow:
        w /= settings.w_tr_factor
    return min(max(w, settings.w_tr_min), settings.w_tr_max)


def _fit_guess(problem: Problem, guess: Trajectory) -> Trajectory:
    if guess.K != problem.K:
        raise GuessError(f"initial guess has K = {guess.K} nodes but the problem has K = {problem.K}")
    # (Trajectory itself guarantees finite z and t_f > 0)
    z = np.array(guess.z)
    z[CONTROL] = project_thrust(z[CONTROL], problem)
    return Trajectory(z, guess.t_f)


def project_thrust(U: np.ndarray, problem: Problem) -> np.ndarray:
    """The guess's thrust (3 x K) moved into the thrust set: within delta_max of body e1 and
    T_min <= |T| <= T_max, and along e1 at the last node; thrust already inside is unchanged.

    Why: the lower bound is linearized about the reference thrust direction (d . T >= T_min,
    d = T_ref / |T_ref|), and for a reference further than delta_max + acos(T_min / T_max) from
    e1 no thrust in the gimbal cone meets it, so the first subproblem is infeasible. Samples
    of the model do this at a node now and then (docs/journal.md)."""
    U = np.array(U, dtype=float)
    U[:, np.linalg.norm(U, axis=0) <= 1e-12] = np.array([[problem.T_min], [0.0], [0.0]])
    delta = math.radians(problem.delta_max_deg)
    norm = np.linalg.norm(U, axis=0)
    lateral = np.linalg.norm(U[1:], axis=0)
    outside = np.arctan2(lateral, U[0]) > delta
    if np.any(outside):
        # rotate towards e1 in the plane of e1 and the thrust (along e1 if it has no lateral part)
        unit_lat = np.where(lateral > 1e-12, U[1:] / np.maximum(lateral, 1e-12), 0.0)
        U[0, outside] = norm[outside] * math.cos(delta)
        U[1:, outside] = norm[outside] * math.sin(delta) * unit_lat[:, outside]
    # the final thrust must lie along body e1 (a boundary condition): a reference with no e1
    # part there (a 90 deg gimbal lets the rotation above end at 90 deg) leaves d . T >= T_min
    # unmeetable at the last node, so the last node's guess is put on e1 with its magnitude
    U[:, -1] = (np.linalg.norm(U[:, -1]), 0.0, 0.0)
    return _clip_thrust(U, problem)


def _finite(disc) -> bool:
    return bool(np.isfinite(disc.A).all() and np.isfinite(disc.B).all() and np.isfinite(disc.C).all()
                and np.isfinite(disc.S).all() and np.isfinite(disc.defect).all())
