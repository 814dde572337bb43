"""End-to-end SCvx tests in the style of cvxgrp/cvxpygen's test_E2E_*: parametrized over
sampled problems x conic solvers, each result checked against an independent reference
(an adaptive integrator of independently written dynamics, the other solver, the mirrored
problem, a warm restart) within a stated tolerance.

Every (problem, solver) pair is solved once per module (fixture `solved`) and shared.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from trajdiffuser.errors import GuessError, UserError
from trajdiffuser.layout import Trajectory
from trajdiffuser.optimizer import STATUSES, Settings, check_solution, cold_start, solve
from trajdiffuser.optimizer.check import CONSTRAINT_TOL, TERMINAL_TOL, node_violations, propagate
from trajdiffuser.optimizer.socp import STC_AOA_MARGIN, STC_BAND, stc_linearization, stc_value
from trajdiffuser.problem import StcAoa, sample_problem

from _reference import MIRROR_ROWS, angle_of_attack_deg, dcm_IB, mirror_problem, propagate_foh

SEED = 0
# The first four problems of root seed 0 with T/W >= 1.05 (test_problem_choice checks it).
INDICES = (0, 1, 2, 3)
SOLVERS = ("clarabel", "ecos")
T_F_TOL = 1e-4  # agreement of t_f between independent routes to the same optimum
MIRROR_Z_TOL = 1e-3  # agreement of the mirrored trajectory

PROBLEM_SOLVER = [(i, s) for i in INDICES for s in SOLVERS]


@pytest.fixture(scope="module")
def solved():
    cache: dict = {}

    def get(index: int, solver: str = "clarabel", mirrored: bool = False):
        key = (index, solver, mirrored)
        if key not in cache:
            p = sample_problem(SEED, index)
            if mirrored:
                p = mirror_problem(p)
            cache[key] = (p, solve(p, settings=Settings(solver=solver)))
        return cache[key]

    return get


def test_problem_choice():
    tw = [sample_problem(SEED, i).thrust_to_weight for i in range(max(INDICES) + 1)]
    assert [i for i, r in enumerate(tw) if r >= 1.05][:len(INDICES)] == list(INDICES)


# ---------------------------------------------------------------------------------------
# convergence and the independent checks
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("index,solver", PROBLEM_SOLVER)
def test_converges_and_passes_check(solved, index, solver):
    p, r = solved(index, solver)
    assert r.status == "converged", r.reason
    assert r.converged is True and r.status in STATUSES
    assert r.solver == solver and r.warm_start is False
    assert 1 <= r.iterations <= Settings().max_iterations
    assert r.trajectory is not None and r.trajectory.K == p.K
    assert r.t_f == r.trajectory.t_f and 0 < r.t_f < 20
    assert r.m_final == r.trajectory.z[13, -1]
    c = r.check
    assert c is not None and c.passed
    assert c.terminal_position_error <= TERMINAL_TOL
    assert c.terminal_velocity_error <= TERMINAL_TOL
    assert c.max_constraint_violation <= CONSTRAINT_TOL


@pytest.mark.parametrize("index,solver", PROBLEM_SOLVER)
def test_recheck_with_check_solution(solved, index, solver):
    p, r = solved(index, solver)
    c = check_solution(p, r.trajectory.z, r.trajectory.t_f)
    assert c.passed
    assert c.to_dict() == r.check.to_dict()  # deterministic and the same as solve's own check


@pytest.mark.parametrize("index,solver", PROBLEM_SOLVER)
def test_independent_propagation(solved, index, solver):
    """Integrate independently written dynamics under the solution's FOH controls."""
    p, r = solved(index, solver)
    z = r.trajectory.z
    Xp = propagate_foh(p, z, r.t_f)
    assert np.linalg.norm(Xp[0:3, -1]) <= TERMINAL_TOL
    assert np.linalg.norm(Xp[3:6, -1] - np.array(p.v_f)) <= TERMINAL_TOL
    assert np.abs(Xp - z[:14]).max() <= TERMINAL_TOL
    assert abs(np.linalg.norm(Xp[6:10, -1]) - 1.0) <= 1e-8


def test_check_propagation_matches_the_reference_integrator(solved):
    """The check's propagation (LSODA) and the tests' own (DOP853, independently written
    dynamics) reach the same nodes to integrator tolerance."""
    for index in (0, 1):
        p, r = solved(index, "clarabel")
        z = r.trajectory.z
        assert np.abs(propagate(p, z, r.t_f) - propagate_foh(p, z, r.t_f)).max() <= 1e-7


def test_check_propagation_falls_back_to_dop853(solved, monkeypatch, recwarn):
    """Intervals LSODA does not finish (here: a step budget of 1) are integrated by DOP853,
    silently and to the same nodes."""
    import trajdiffuser.optimizer.check as check

    p, r = solved(1, "clarabel")
    z = r.trajectory.z
    monkeypatch.setattr(check, "LSODA_MAX_STEPS", 1)
    assert np.abs(propagate(p, z, r.t_f) - propagate_foh(p, z, r.t_f)).max() <= 1e-7
    assert not [w for w in recwarn if "ODEint" in str(w.category)]


@pytest.mark.parametrize("index,solver", PROBLEM_SOLVER)
def test_node_constraints(solved, index, solver):
    p, r = solved(index, solver)
    z = r.trajectory.z
    tol = CONSTRAINT_TOL
    T = z[14:17]
    thrust = np.linalg.norm(T, axis=0)
    assert thrust.min() >= p.T_min - tol
    assert thrust.max() <= p.T_max + tol
    gimbal_deg = np.degrees(np.arccos(np.clip(T[0] / thrust, -1, 1)))
    assert np.all(T[0] >= math.cos(math.radians(p.delta_max_deg)) * thrust - tol), gimbal_deg.max()
    assert z[13].min() >= p.m_dry - tol
    assert np.all(np.diff(z[13]) <= tol)  # mass only decreases
    # boundary conditions
    assert z[:14, 0] == pytest.approx(p.x0, abs=tol)
    assert z[0:3, -1] == pytest.approx([0, 0, 0], abs=tol)
    assert z[3:6, -1] == pytest.approx(p.v_f, abs=tol)
    assert z[6:10, -1] == pytest.approx([1, 0, 0, 0], abs=tol)
    assert z[10:13, -1] == pytest.approx([0, 0, 0], abs=tol)
    assert z[15:17, -1] == pytest.approx([0, 0], abs=tol)
    assert max(node_violations(p, z).values()) <= tol


# ---------------------------------------------------------------------------------------
# independent routes to the same t_f
# ---------------------------------------------------------------------------------------

# Problem 3 was a strict xfail here until frozen points were polished (Settings.polish_*):
# Clarabel froze at 6.59968 after 32 iterations (frozen after 25), 1.6e-4 above ECOS's 6.59952;
# its polish now reaches 6.59953. (Problem 2 was such a case until rho_shrink = -2.)
@pytest.mark.parametrize("index", INDICES)
def test_solvers_agree_on_t_f(solved, index):
    _, rc = solved(index, "clarabel")
    _, re = solved(index, "ecos")
    assert rc.converged and re.converged
    assert abs(re.t_f - rc.t_f) <= T_F_TOL, f"t_f clarabel {rc.t_f:.7f}, ecos {re.t_f:.7f}"


@pytest.mark.parametrize("index,solver", PROBLEM_SOLVER)
def test_mirrored_problem(solved, index, solver):
    """Mirroring across the lateral axis 3 maps the solution to the mirrored solution."""
    p, r = solved(index, solver)
    pm, rm = solved(index, solver, mirrored=True)
    assert rm.converged, rm.reason
    assert abs(rm.t_f - r.t_f) <= T_F_TOL, f"t_f {r.t_f:.7f} vs mirrored {rm.t_f:.7f}"
    dz = np.abs(MIRROR_ROWS[:, None] * r.trajectory.z - rm.trajectory.z).max()
    assert dz <= MIRROR_Z_TOL, f"mirrored trajectory differs by {dz:.2e}"


def test_mirror_map_is_a_symmetry_of_the_check(solved):
    """The mirror of a solution passes the mirrored problem's check: the map itself is right."""
    p, r = solved(INDICES[0], "clarabel")
    pm = mirror_problem(p)
    zm = MIRROR_ROWS[:, None] * r.trajectory.z
    cm = check_solution(pm, zm, r.t_f)
    assert cm.passed
    assert cm.terminal_position_error == pytest.approx(r.check.terminal_position_error, rel=1e-6, abs=1e-12)


# Problem 3 with Clarabel: its polished point (6.59953) is stationary only to the stopping
# tolerance, and a restart with the warm-start weight zigzags away from it (strict: drop the mark
# when it passes).
ZIGZAG = pytest.mark.xfail(strict=True, reason=(
    "problem 3 lies in a zigzag region: the restart from the polished 6.59953 with w_tr_warm ends at "
    "6.60351 after 52 iterations (the 6.59968 frozen point before polishing ended at 6.62276)"))


@pytest.mark.parametrize("index,solver", [pytest.param(i, s, marks=[ZIGZAG] if (i, s) == (3, "clarabel") else [])
                                          for i, s in PROBLEM_SOLVER])
def test_warm_start_from_solution(solved, index, solver):
    p, r = solved(index, solver)
    w = solve(p, warm_start=r.trajectory, settings=Settings(solver=solver))
    assert w.converged and w.warm_start is True
    assert w.iterations <= 2, f"{w.iterations} iterations, t_f {r.t_f:.7f} -> {w.t_f:.7f}"
    assert abs(w.t_f - r.t_f) <= T_F_TOL, f"t_f {r.t_f:.7f} -> {w.t_f:.7f}"


def test_frozen_point_is_polished(solved):
    """Problem 3 runs past freeze_after with Clarabel and froze at a non-stationary 6.59968; the
    polish restarts it and keeps the lower, checked t_f, counting both runs' iterations."""
    p, r = solved(3, "clarabel")
    frozen = solve(p, settings=Settings(polish_iterations=0))
    assert frozen.converged and not frozen.polished and frozen.iterations >= Settings().freeze_after + 2
    assert r.converged and r.polished and r.check.passed
    assert r.t_f < frozen.t_f - 1e-4
    assert frozen.iterations < r.iterations <= frozen.iterations + Settings().polish_iterations
    assert len(r.history) == r.iterations
    _, quick = solved(1, "clarabel")  # a solve that ends before the freeze is not touched
    assert not quick.polished and quick.iterations < Settings().freeze_after


def test_a_frozen_point_far_off_its_optimum_is_polished_to_it():
    """Regression (session 27): this STC solve froze at t_f 4.97, 53 % above the optimum that
    warm starts reach (3.2485); its polish needs 22 iterations, past the old budget of 12."""
    problem = sample_problem(20261374, 33).replace(stc_aoa=StcAoa())
    r = solve(problem)
    assert r.converged and r.polished, r.reason
    assert r.t_f < 3.249


def test_reset_w_tr_feasible_saves_iterations(solved):
    """Opt-in `reset_w_tr_feasible`: once the virtual control first vanishes, w_tr restarts at
    its first value instead of the larger weight the infeasible phase's zigzags built up, and
    problem 1 reaches the same t_f in fewer iterations (12 against 15 when measured)."""
    p, r = solved(1, "clarabel")
    on = solve(p, settings=Settings(reset_w_tr_feasible=True))
    assert on.converged and abs(on.t_f - r.t_f) <= T_F_TOL
    assert on.iterations < r.iterations
    first = next(k for k, h in enumerate(r.history) if h.nu_norm <= Settings().nu_tol)
    assert r.history[first + 1].w_tr > Settings().w_tr  # off (the default): the weight stays up
    assert on.history[first + 1].w_tr <= Settings().w_tr  # on: it restarts
    assert [(h.t_f, h.w_tr) for h in on.history[:first + 1]] == [(h.t_f, h.w_tr) for h in r.history[:first + 1]]


def test_warm_start_tries_the_exact_subproblem_first(solved):
    """A warm start solves its first subproblem without virtual control when it can (the L1
    penalty is exact, so the iterates are the same) and falls back to the penalized form when
    the linearization needs virtual control (here: the straight-line guess given as a warm
    start, which must then retrace the cold solve)."""
    p, r = solved(0, "clarabel")
    rng = np.random.default_rng(0)
    guess = Trajectory(r.trajectory.z * (1 + 0.01 * rng.standard_normal(r.trajectory.z.shape)), r.t_f * 1.01)
    on, off = (solve(p, warm_start=guess, settings=Settings(warm_exact_first=flag)) for flag in (True, False))
    assert on.converged and off.converged
    assert on.iterations == off.iterations and abs(on.t_f - off.t_f) <= 1e-6
    assert on.history[0].nu_norm == 0.0  # solved by the exact form, which has no virtual control at all
    same_weights = Settings(w_tr_warm=Settings().w_tr)
    retraced = solve(p, warm_start=cold_start(p), settings=same_weights)
    assert retraced.history[0].nu_norm > 1e-3  # the exact form was infeasible: penalized, with virtual control
    assert retraced.iterations == r.iterations and abs(retraced.t_f - r.t_f) <= 1e-9


# ---------------------------------------------------------------------------------------
# stationarity, shown against a reference stationary point
# ---------------------------------------------------------------------------------------

REF_INDEX = 1
# A constant, light trust-region weight (w_tr_min = w_tr_max, and no fallback growth) and a
# tight stationarity tolerance let SCvx run on until t_f no longer moves because the point is
# stationary, not because the trust region froze it.
REF_SETTINGS = Settings(w_tr=0.003, w_tr_warm=0.003, w_tr_min=0.003, w_tr_max=0.003, w_tr_growth=1.0,
                        freeze_after=400, opt_tol=1e-8, max_iterations=400)


@pytest.fixture(scope="module")
def reference(solved):
    p, r = solved(REF_INDEX, "clarabel")
    ref = solve(p, warm_start=r.trajectory, settings=REF_SETTINGS)
    assert ref.converged, ref.reason
    return p, r, ref


@pytest.mark.parametrize("solver", SOLVERS)
def test_reference_point_is_stationary(reference, solver):
    """At a stationary point the criteria above hold: a warm restart converges at once, to the
    same t_f, for either solver."""
    p, _, ref = reference
    assert ref.check.passed
    w = solve(p, warm_start=ref.trajectory, settings=Settings(solver=solver))
    assert w.converged and w.iterations <= 2
    assert abs(w.t_f - ref.t_f) <= T_F_TOL


def test_default_result_is_stationary(reference):
    """Default Settings return a point at least as good as the reference stationary point
    reached from it (to T_F_TOL). (Was a strict xfail with the geometric w_tr growth: default
    t_f 3.6854 vs stationary 3.3895, +8.7 %.)"""
    _, r, ref = reference
    assert r.t_f <= ref.t_f + T_F_TOL, f"default t_f {r.t_f:.6f}, stationary t_f {ref.t_f:.6f}"


# ---------------------------------------------------------------------------------------
# other solvers, guesses, settings, results
# ---------------------------------------------------------------------------------------

QOCO_INDEX = 2


def test_qoco(solved):
    p, rc = solved(QOCO_INDEX, "clarabel")
    _, r = solved(QOCO_INDEX, "qoco")
    assert r.converged, r.reason
    assert r.check.passed and r.solver == "qoco"
    assert max(node_violations(p, r.trajectory.z).values()) <= CONSTRAINT_TOL
    assert abs(r.t_f - rc.t_f) <= 0.05 * rc.t_f  # same basin (QOCO's paths differ more than ECOS's)


def test_warm_start_with_wrong_K_raises(solved):
    p, r = solved(INDICES[0], "clarabel")
    z = r.trajectory.z[:, ::2]  # 10 nodes instead of 20
    with pytest.raises(GuessError, match="K"):
        solve(p, warm_start=Trajectory(z, r.t_f))
    assert issubclass(GuessError, UserError)


def test_warm_start_thrust_outside_the_gimbal_cone_is_projected(solved):
    from trajdiffuser.optimizer.scvx import project_thrust

    p, r = solved(INDICES[0], "clarabel")
    U = r.trajectory.z[14:]
    # unchanged inside the set (the last node's lateral thrust, ~1e-10 from the solver, set to 0)
    np.testing.assert_allclose(project_thrust(_clip_into_set(U, p), p), _clip_into_set(U, p), atol=1e-8)
    z = r.trajectory.z.copy()
    z[14:, 5:8] = -z[14:, 5:8]  # thrust pointing backwards at three nodes: d . T >= T_min unreachable
    z[14:, 9] = 0.0
    projected = project_thrust(z[14:], p)
    norm = np.linalg.norm(projected, axis=0)
    assert np.all(norm >= p.T_min - 1e-12) and np.all(norm <= p.T_max + 1e-12)
    assert np.all(projected[0] >= math.cos(math.radians(p.delta_max_deg)) * norm - 1e-12)
    warm = solve(p, warm_start=Trajectory(z, r.t_f))
    assert warm.converged, warm.reason  # was 'subproblem 1: infeasible' before the projection
    assert abs(warm.t_f - r.t_f) <= 1e-3 * r.t_f


def test_warm_start_final_thrust_without_an_e1_part_is_put_on_e1(solved):
    """With a 90 deg gimbal the rotation into the cone can end exactly at 90 deg; at the last
    node, whose thrust must lie along e1, d . T >= T_min is then unmeetable (this made the first
    subproblem of unconditional samples' problems infeasible)."""
    from trajdiffuser.optimizer.scvx import project_thrust

    p, _ = solved(INDICES[0], "clarabel")
    p90 = p.replace(delta_max_deg=90.0)
    cold = solve(p90)
    assert cold.converged, cold.reason
    z = cold.trajectory.z.copy()
    z[14:, -1] = (-0.4, 0.3, 0.0)  # backwards and sideways at the last node
    projected = project_thrust(z[14:], p90)
    np.testing.assert_allclose(projected[:, -1], (0.5, 0.0, 0.0))
    warm = solve(p90, warm_start=Trajectory(z, cold.t_f))
    assert warm.converged, warm.reason  # was 'subproblem 1: infeasible'
    assert abs(warm.t_f - cold.t_f) <= 1e-3 * cold.t_f


def _clip_into_set(U, p):
    norm = np.linalg.norm(U, axis=0)
    return U * (np.clip(norm, p.T_min, p.T_max) / norm)


@pytest.mark.parametrize("bad", [np.zeros((16, 20)), np.zeros((17, 2)), np.zeros(17)])
def test_trajectory_shape_is_checked(bad):
    with pytest.raises(GuessError):
        Trajectory(bad, 3.0)


@pytest.mark.parametrize("t_f", [0.0, -1.0, math.nan, math.inf])
def test_trajectory_t_f_is_checked(t_f):
    with pytest.raises(GuessError):
        Trajectory(np.ones((17, 20)), t_f)


def test_trajectory_rejects_non_finite():
    z = np.ones((17, 20))
    z[3, 4] = math.nan
    with pytest.raises(GuessError):
        Trajectory(z, 3.0)


def test_trajectory_npz_round_trip(solved, tmp_path):
    _, r = solved(INDICES[0], "clarabel")
    path = tmp_path / "guess.npz"
    r.trajectory.save_npz(path)
    back = Trajectory.load_npz(path)
    assert np.array_equal(back.z, r.trajectory.z) and back.t_f == r.t_f
    assert not back.z.flags.writeable
    np.savez(tmp_path / "bad.npz", x=np.zeros(3))
    with pytest.raises(GuessError):
        Trajectory.load_npz(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(GuessError):
        Trajectory.load_npz(tmp_path / "junk.npz")


@pytest.mark.parametrize("name", ["mosek", "CLARABEL", "", "scs"])
def test_unknown_solver_raises(name):
    with pytest.raises(UserError) as info:
        Settings(solver=name)
    assert "clarabel" in str(info.value)


def test_bad_max_iterations():
    with pytest.raises(UserError):
        Settings(max_iterations=0)


@pytest.mark.parametrize("index,solver", PROBLEM_SOLVER[:2])
def test_history_and_time_split(solved, index, solver):
    p, r = solved(index, solver)
    assert len(r.history) == r.iterations
    assert [h.iteration for h in r.history] == list(range(1, r.iterations + 1))
    for h in r.history:
        for f in dataclasses.fields(h):
            v = getattr(h, f.name)
            assert math.isfinite(v), f.name
            if f.name not in ("cost", "rho"):  # rho < 0: the step increased J
                assert v >= 0, f"{f.name} = {v}"
    assert r.history[-1].t_f == r.t_f
    last = r.history[-1]
    s = Settings()
    assert last.nu_norm <= s.nu_tol and last.defect <= s.defect_tol
    assert abs(last.t_f - r.history[-2].t_f) <= s.opt_tol
    # the weight moves only by the trust-region update's factors, within its bounds
    factors = {1.0, s.w_tr_factor, 1 / s.w_tr_factor, s.w_tr_growth}
    for a, b in zip(r.history, r.history[1:]):
        assert s.w_tr_min <= b.w_tr <= s.w_tr_max
        assert any(b.w_tr == pytest.approx(a.w_tr * f, rel=1e-12) for f in factors) or b.w_tr in (s.w_tr_min, s.w_tr_max)
    split = [r.time_discretize_s, r.time_solve_s, r.time_check_s, r.time_other_s]
    assert all(t >= 0 for t in split) and r.time_discretize_s > 0 and r.time_solve_s > 0 and r.time_check_s > 0
    assert sum(split) == pytest.approx(r.wall_s, rel=1e-6, abs=1e-6)
    assert r.time_solve_s >= sum(h.subproblem_s for h in r.history) - 1e-9
    assert sum(h.solver_s for h in r.history) <= r.time_solve_s  # the conic solver runs inside the subproblem's solve
    summary = json.loads(json.dumps(r.summary()))
    assert {"status", "converged", "iterations", "t_f", "m_final", "wall_s"} <= set(summary)
    assert len(summary["history"]) == r.iterations


def test_cold_start_fits_the_boundary():
    p = sample_problem(SEED, INDICES[0])
    g = cold_start(p)
    assert g.K == p.K and g.t_f == p.t_f_guess
    assert g.z[:14, 0] == pytest.approx(np.concatenate([p.r0, p.v0, [1, 0, 0, 0], [0, 0, 0], [p.m_wet]]))
    assert g.z[0:3, -1] == pytest.approx([0, 0, 0]) and g.z[3:6, -1] == pytest.approx(p.v_f)


def test_infeasible_result_fields():
    p = sample_problem(SEED, INDICES[0])
    p = p.replace(T_max=0.9 * p.m_wet, T_min=min(p.T_min, 0.5))
    r = solve(p, settings=Settings(solver="ecos"))
    assert r.status == "infeasible" and not r.converged and r.iterations == 0
    assert r.history == [] and r.check is None and math.isnan(r.m_final)
    json.dumps(r.summary(), allow_nan=True)


# ---------------------------------------------------------------------------------------
# the angle-of-attack state-triggered constraint
# ---------------------------------------------------------------------------------------

STC_INDEX = 2  # its unconstrained optimum reaches |v| ~ 2.95 > V_alpha with a large angle of attack


@pytest.fixture(scope="module")
def stc_case(solved):
    p, r = solved(STC_INDEX, "clarabel")
    ps = p.replace(stc_aoa=StcAoa())
    return p, r, ps, solve(ps)


def test_stc_is_active_on_the_unconstrained_optimum(stc_case):
    p, r, ps, _ = stc_case
    stc = ps.stc_aoa
    z = r.trajectory.z
    speed = np.linalg.norm(z[3:6], axis=0)
    aoa = angle_of_attack_deg(z)
    violating = (speed > stc.V_alpha) & (aoa > stc.alpha_max_deg)
    assert violating.any(), "pick another problem: the STC would be inactive"
    h = stc_value(z[:14], stc.V_alpha, math.radians(stc.alpha_max_deg))
    assert h.max() > 1e-3


def test_stc_solution_satisfies_the_constraint(stc_case):
    p, r, ps, rs = stc_case
    assert rs.converged, rs.reason
    assert rs.check.passed and "stc_aoa" in rs.check.violations
    stc = ps.stc_aoa
    z = rs.trajectory.z
    h = stc_value(z[:14], stc.V_alpha, math.radians(stc.alpha_max_deg))
    assert h.max() <= 1e-6
    speed = np.linalg.norm(z[3:6], axis=0)
    aoa = angle_of_attack_deg(z)
    triggered = speed > stc.V_alpha + 1e-6
    assert np.all(aoa[triggered] <= stc.alpha_max_deg + 1e-3), (speed, aoa)
    # the other constraints still hold
    assert max(v for k, v in node_violations(ps, z).items()) <= CONSTRAINT_TOL


def _stc_nodes(speeds, aoa_deg, V_alpha=2.0):
    """Nodes (14 x K states) descending at these speeds with the body axis tilted by these
    angles of attack from -v (a rotation about the body's y axis)."""
    K = len(speeds)
    X = np.zeros((14, K))
    X[3] = -np.asarray(speeds, float)  # straight down along the inertial first axis
    half = np.radians(np.asarray(aoa_deg, float)) / 2
    X[6], X[8] = np.cos(half), np.sin(half)
    return X


def _linearized_h(X, dX, V_alpha=2.0, alpha_max=math.radians(10.0)):
    H, h = stc_linearization(X, V_alpha, alpha_max)
    return h + np.sum(H * dX[3:10], axis=0)


def test_stc_linearization_is_the_gradient_away_from_the_trigger():
    X = _stc_nodes([2.6, 3.0, 1.0], [15.0, 5.0, 40.0])  # triggered and violated, triggered and held, slow
    H, h = stc_linearization(X, 2.0, math.radians(10.0))
    assert np.allclose(h, stc_value(X, 2.0, math.radians(10.0)))
    eps = 1e-6
    for row in range(3, 10):
        dX = np.zeros_like(X)
        dX[row] = eps
        fd = (stc_value(X + dX, 2.0, math.radians(10.0)) - stc_value(X - dX, 2.0, math.radians(10.0))) / (2 * eps)
        assert np.allclose(H[row - 3], fd, atol=1e-6), row
    assert not H[:, 2].any() and h[2] == 0.0  # far below the trigger the cSTC asks nothing


def _c_reference(X, alpha_max=math.radians(10.0)):
    """c = cos(alpha_max) |v| + (C_IB(q) e1) . v at every node, <= 0 where the angle is held."""
    return np.array([math.cos(alpha_max) * np.linalg.norm(X[3:6, k]) + (dcm_IB(X[6:10, k]) @ [1.0, 0, 0]) @ X[3:6, k]
                     for k in range(X.shape[1])])


def test_stc_linearization_keeps_one_branch_at_the_trigger():
    """Regression (session 27): at |v| = V_alpha the product form's gradient is 0, so a
    subproblem could speed a node past the trigger with its angle of attack violated. Within
    the band each node keeps one branch: the angle (h = band c) or the speed (h = max(c, band)
    (|v| - V_alpha)), their gradients those of c and |v| (finite differences of an independent c)."""
    V_alpha, band = 2.0, STC_BAND * 2.0
    below, above = V_alpha - 0.5 * band, V_alpha + 0.5 * band
    c_margin = STC_AOA_MARGIN * V_alpha  # an angle of attack that misses 10 deg by less than the margin:
    slight = math.degrees(math.acos(math.cos(math.radians(10.0)) - 0.5 * c_margin / above))
    X = _stc_nodes([below, below, below, above, above], [25.0, 5.0, slight, 25.0, slight])
    angle, speed = [1, 4], [0, 2, 3]  # held angle, or triggered and within the margin / else
    H, h = stc_linearization(X, V_alpha, math.radians(10.0))
    c = _c_reference(X)
    assert c[2] > 0 and c[4] > 0 and c[4] < c_margin and c[1] < 0
    speeds = np.linalg.norm(X[3:6], axis=0)
    np.testing.assert_allclose(h[angle], band * c[angle], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(h[speed], np.maximum(c[speed], band) * (speeds[speed] - V_alpha), rtol=1e-9)
    eps = 1e-6
    for row in range(3, 10):
        dX = np.zeros_like(X)
        dX[row] = eps
        dc = (_c_reference(X + dX) - _c_reference(X - dX)) / (2 * eps)
        np.testing.assert_allclose(H[row - 3, angle], band * dc[angle], atol=1e-6)
        d_speed = (np.linalg.norm((X + dX)[3:6], axis=0) - np.linalg.norm((X - dX)[3:6], axis=0)) / (2 * eps)
        np.testing.assert_allclose(H[row - 3, speed], np.maximum(c[speed], band) * d_speed[speed], atol=1e-6)
    # so a step that speeds the violated nodes past the trigger is refused, the held ones may
    faster = np.zeros_like(X)
    faster[3] = -0.05 * V_alpha
    h_new = h + np.sum(H * faster[3:10], axis=0)
    assert np.all(h_new[[0, 2, 3]] > 0) and h_new[1] <= 0
    # h joins the product form at the band's triggered edge, on either branch
    for aoa in (5.0, 25.0):
        edge = _stc_nodes([V_alpha + band * (1 - 1e-9), V_alpha + band * (1 + 1e-9)], [aoa, aoa])
        h_edge = stc_linearization(edge, V_alpha, math.radians(10.0))[1]
        np.testing.assert_allclose(h_edge[0], h_edge[1], rtol=1e-6)
        np.testing.assert_allclose(h_edge[1], stc_value(edge, V_alpha, math.radians(10.0))[1], rtol=1e-12)


@pytest.mark.parametrize("index", [23, 16])
def test_stc_warm_starts_near_its_optimum_converge_at_once_where_the_trigger_binds(index):
    """Regression (session 27): on these problems nodes ride the trigger speed at the STC
    optimum. SCvx restarted from it with 1 % noise wandered across the trigger (problem 16: 43
    iterations from this optimum, 23: 22; problem 23 from the optimum itself: 20) and takes 4."""
    problem = sample_problem(20261371, index).replace(stc_aoa=StcAoa())
    cold = solve(problem)
    assert cold.converged, cold.reason
    z, t_f = cold.trajectory.z, float(cold.t_f)
    speed = np.linalg.norm(z[3:6], axis=0)
    assert np.any(np.abs(speed - problem.stc_aoa.V_alpha) < 1e-3), "pick another problem: nothing rides the trigger"
    again = solve(problem, warm_start=cold.trajectory)
    assert again.converged and again.iterations <= 2, (again.iterations, again.reason)
    rng = np.random.default_rng(0)
    noisy = z + 0.01 * np.abs(z).max(axis=1, keepdims=True) * rng.standard_normal(z.shape)
    near = solve(problem, warm_start=Trajectory(noisy, t_f * (1 + 0.01 * rng.standard_normal())))
    assert near.converged and near.iterations <= 8, (near.iterations, near.reason)
    for r in (again, near):
        assert abs(r.t_f - t_f) <= 1e-3 * t_f


def test_stc_solve_stops_only_once_the_nonlinear_stc_holds():
    """Regression (session 27): this solve met the stopping rule with the STC's nonlinear value
    at 1.06e-6 on one node (its slack bounds only the linearized h), so the nonlinear check
    refused it and the solve came back unconverged; the rule now tests h itself."""
    problem = sample_problem(20261372, 18).replace(stc_aoa=StcAoa())
    r = solve(problem)
    assert r.converged, r.reason
    z = r.trajectory.z
    assert stc_value(z[:14], 2.0, math.radians(10.0)).max() <= CONSTRAINT_TOL


def test_a_failed_solve_does_not_poison_the_next():
    """Regression: a wild warm start (an untrained model's sample, stored in tests/data) made
    Clarabel fail, and CVXPY's reused solver object then failed every later subproblem too."""
    from pathlib import Path

    problem = sample_problem(3, 1)
    wild = Trajectory.load_npz(Path(__file__).parent / "data" / "wild_warm_start.npz")
    assert not solve(problem, warm_start=wild).converged
    assert solve(problem).converged


def test_overflowing_warm_start_is_a_solver_error_not_a_crash():
    problem = sample_problem(3, 1)
    z = np.random.default_rng(1).normal(size=(17, problem.K)) * 1e120
    r = solve(problem, warm_start=Trajectory(z, 69.0))
    assert r.status == "solver_error" and not r.converged


def test_thrust_limited_failure_is_explained():
    """A cold solve that ends on virtual control says where: here, as on every failure measured
    (docs/benchmarks.md), on q0 of the first interval, the subproblem inflating |q| to gain
    thrust. The same problem with 15 % more T_max converges, so the diagnosis is right."""
    p = sample_problem(5, 91)  # T/W 1.40, yet it cannot stop in time
    r = solve(p)
    assert r.status == "max_iterations"
    assert "virtual control" in r.reason and "on q0 in interval 1" in r.reason
    assert "more thrust than T_max" in r.reason
    stronger = solve(dataclasses.replace(p, T_max=1.15 * p.T_max))
    assert stronger.converged, stronger.reason


def test_prepare_changes_no_result():
    """optimizer.prepare only moves once-per-process work ahead; solves stay history-independent."""
    from trajdiffuser.optimizer import prepare

    p = sample_problem(SEED, 1)
    before = solve(p)
    prepare(p)
    after = solve(p)
    assert after.iterations == before.iterations and after.t_f == before.t_f
    assert prepare(sample_problem(3, 0)) is None  # infeasible (T/W < 1): nothing to prepare
