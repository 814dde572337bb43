"""Gauss-Newton projection of a trajectory onto the nonlinear dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from trajdiffuser.evaluate.metrics import node_defects
from trajdiffuser.optimizer import solve
from trajdiffuser.problem import sample_problem
from trajdiffuser.projection import fixed_entries, project_onto_dynamics


@pytest.fixture(scope="module")
def problem_and_solution():
    problem = sample_problem(3, 1)
    return problem, solve(problem).trajectory


def test_a_solution_stays_where_it_is(problem_and_solution):
    problem, sol = problem_and_solution
    out = project_onto_dynamics(problem, sol.z, sol.t_f)
    np.testing.assert_allclose(out.z, sol.z, atol=1e-6)
    assert abs(out.t_f - sol.t_f) < 1e-6


def test_a_perturbed_solution_is_pulled_back_onto_the_dynamics(problem_and_solution):
    problem, sol = problem_and_solution
    rng = np.random.default_rng(0)
    fixed = fixed_entries(problem.K)
    z = sol.z + np.where(fixed, 0.0, 0.02 * rng.normal(size=sol.z.shape))
    before = np.abs(node_defects(z, sol.t_f * 1.05, problem)).sum()
    out = project_onto_dynamics(problem, z, sol.t_f * 1.05, iterations=4)
    after = np.abs(node_defects(out.z, out.t_f, problem)).sum()
    assert after < 1e-4 * before  # Gauss-Newton: quadratic once close
    assert out.defects == sorted(out.defects, reverse=True) and len(out.defects) == 5
    np.testing.assert_array_equal(out.z[fixed], z[fixed])  # the boundary conditions stay exact


def test_a_step_that_does_not_help_is_not_taken(problem_and_solution):
    problem, sol = problem_and_solution
    out = project_onto_dynamics(problem, sol.z, -1.0)  # no propagation possible from t_f < 0
    assert out.defects == [np.inf] and out.t_f == -1.0
