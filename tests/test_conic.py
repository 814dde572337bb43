"""The default Clarabel backend (optimizer/conic.py, assembled without CVXPY) solves the same
subproblem as the CVXPY model (optimizer/subproblem.py): both are set to the same iterates and
weights and their solutions compared, for both structures (with and without the
angle-of-attack cSTC) and with the optional thrust regularization on."""

from __future__ import annotations

import numpy as np
import pytest

from trajdiffuser import cli
from trajdiffuser.dynamics import Vehicle
from trajdiffuser.optimizer import Settings, cold_start, solve
from trajdiffuser.optimizer.conic import NO_VIRTUAL_CONTROL, ClarabelSubproblem, _Assembly, _Pattern
from trajdiffuser.optimizer.discretize import discretize
from trajdiffuser.optimizer.socp import SOLVERS, Structure
from trajdiffuser.optimizer.subproblem import Subproblem
from trajdiffuser.problem import StcAoa, sample_problem

# Both are interior-point solutions to Clarabel's tolerance (1e-8, relative), of a problem
# whose variables are O(1-10): they agree to ~1e-5 at worst (measured ~7e-6 on the
# cold-start iterate); the objective to 1e-7 relative.
X_TOL, COST_RTOL = 1e-4, 1e-6


@pytest.fixture(scope="module")
def converged():
    p = sample_problem(0, 2)
    return p, solve(p)


def _iterates(problem, converged_result):
    """The cold start, and the converged solution perturbed by 1 % (a late iterate)."""
    guess = cold_start(problem)
    yield "cold start", np.array(guess.x), np.array(guess.u), guess.t_f
    rng = np.random.default_rng(0)
    z = converged_result.trajectory.z * (1 + 0.01 * rng.standard_normal(converged_result.trajectory.z.shape))
    yield "perturbed solution", z[:14], z[14:], converged_result.t_f * 1.01


@pytest.mark.parametrize("stc", [False, True], ids=["no-stc", "stc"])
@pytest.mark.parametrize("w_reg", [0.0, 0.05], ids=["w_reg-0", "w_reg-0.05"])
def test_direct_backend_solves_the_cvxpy_model(converged, stc, w_reg):
    problem, result = converged
    if stc:
        problem = problem.replace(stc_aoa=StcAoa())
    structure = Structure(problem.K, stc)
    direct, model = ClarabelSubproblem(structure), Subproblem(structure)
    for name, X, U, sigma in _iterates(problem, result):
        disc = discretize(X, U, sigma, Vehicle.from_problem(problem), Settings().substeps)
        for sub in (direct, model):
            sub.set_problem(problem)
            sub.set_weights(1e3, 3e-3, 3e-3, w_reg)
            sub.set_iterate(X, U, sigma, disc)
        a, b = direct.solve("clarabel"), model.solve("clarabel-cvxpy")
        assert a.status == b.status == "optimal", name
        for field in ("X", "U", "nu", "s_stc"):
            va, vb = getattr(a, field), getattr(b, field)
            assert va.shape == vb.shape
            assert np.abs(va - vb).max(initial=0.0) <= X_TOL, f"{name}: {field} differs by {np.abs(va - vb).max():.2e}"
        assert a.sigma == pytest.approx(b.sigma, abs=X_TOL), name
        assert a.cost == pytest.approx(b.cost, rel=COST_RTOL, abs=1e-9), name


def _set(sub, problem, X, U, sigma):
    disc = discretize(X, U, sigma, Vehicle.from_problem(problem), Settings().substeps)
    sub.set_problem(problem)
    sub.set_weights(1e3, 3e-3, 3e-3, 0.0)
    sub.set_iterate(X, U, sigma, disc)


def test_without_virtual_control_the_solution_is_the_same(converged):
    """The exact-penalty argument behind ClarabelSubproblem: about a late iterate, whose
    linearized dynamics can be met without virtual control, the variant with the dynamics as
    equalities has the penalized variant's solution."""
    problem, result = converged
    _, X, U, sigma = list(_iterates(problem, result))[1]
    structure = Structure(problem.K, False)
    penalized, exact = _Assembly(structure, True), _Assembly(structure, False)
    for sub in (penalized, exact):
        _set(sub, problem, X, U, sigma)
    a, b = penalized.solve(), exact.solve(retry=False)
    assert a.status == b.status == "optimal"
    assert np.abs(a.nu).max() <= NO_VIRTUAL_CONTROL and not b.nu.any()
    assert np.abs(a.X - b.X).max() <= X_TOL and np.abs(a.U - b.U).max() <= X_TOL
    assert a.sigma == pytest.approx(b.sigma, abs=X_TOL)
    assert exact.cols.n < penalized.cols.n / 2  # what makes it pay: no nu, no |nu| epigraph


def test_an_iterate_that_needs_virtual_control_falls_back_to_the_penalized_form(converged):
    """The cold start's linearized dynamics cannot be met without virtual control: with the
    exact variant armed, the subproblem must still return the penalized solution."""
    problem, result = converged
    _, X, U, sigma = list(_iterates(problem, result))[0]
    sub = ClarabelSubproblem(Structure(problem.K, False))
    reference = _Assembly(Structure(problem.K, False), True)
    for s in (sub, reference):
        _set(s, problem, X, U, sigma)
    sub._try_exact = True  # as after a solution without virtual control
    got, want = sub.solve(), reference.solve()
    assert got.solved and np.abs(got.nu).max() > 1e-3  # it needed virtual control ...
    assert np.abs(got.nu - want.nu).max() <= X_TOL  # ... and got the penalized solution
    assert not sub._try_exact  # and the next iterate starts penalized again


def test_the_two_clarabel_routes_reach_the_same_solution(converged):
    problem, result = converged
    via_cvxpy = solve(problem, settings=Settings(solver="clarabel-cvxpy"))
    assert result.converged and via_cvxpy.converged
    assert result.solver == "clarabel" and via_cvxpy.solver == "clarabel-cvxpy"
    assert abs(result.t_f - via_cvxpy.t_f) <= 1e-6
    # the optimum is flat along some attitude / thrust profiles (README: the stopping rule):
    # t_f agrees to ~1e-8, the trajectories to ~2e-4 (as test_optimizer's MIRROR_Z_TOL)
    assert np.abs(result.trajectory.z - via_cvxpy.trajectory.z).max() <= 1e-3


def test_cli_offers_every_solver():
    assert cli.SOLVER_CHOICES == SOLVERS


def test_pattern_refuses_a_twice_declared_entry():
    pattern = _Pattern()
    pattern.add([0, 1], [0, 1], 1.0)
    pattern.add([1], [1], 2.0)
    with pytest.raises(AssertionError, match="declared twice"):
        pattern.compile((2, 2))


def test_pattern_gathers_values_into_csc_order():
    import scipy.sparse as sp

    pattern = _Pattern()
    pattern.add([1, 0], [0, 1], 5.0)  # constants: A[1,0] = A[0,1] = 5
    block = pattern.add([0, 1], [0, 1])  # the diagonal, set later
    values = pattern.values()
    assert np.isnan(values[block]).all()
    values[block] = [3.0, 4.0]
    indices, indptr, gather = pattern.compile((2, 2))
    A = sp.csc_matrix((values[gather], indices, indptr), shape=(2, 2))
    assert np.array_equal(A.toarray(), [[3.0, 5.0], [5.0, 4.0]])
