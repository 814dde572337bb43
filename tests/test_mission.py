"""Mission constraints (glide slope, tilt, rate): validated, convexified in both subproblem
routes, met at every node of every converged solution by the independent check, binding on
some problems, and proven infeasible when the fixed initial state breaks them."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from trajdiffuser.errors import ProblemError
from trajdiffuser.optimizer import Settings, solve
from trajdiffuser.optimizer.check import CONSTRAINT_TOL
from trajdiffuser.optimizer.socp import mission_values
from trajdiffuser.problem import Problem, sample_problem

MISSION = {"glideslope_deg": 10.0, "tilt_max_deg": 75.0, "omega_max_deg": 90.0}
SEED = 777  # problems 0, 1, 3, 5 are feasible; the glide slope and rate bind on most of them


@pytest.mark.parametrize("field, value, needle", [
    ("glideslope_deg", 0.0, "(0, 90)"), ("glideslope_deg", 90.0, "(0, 90)"), ("glideslope_deg", -5, "(0, 90)"),
    ("tilt_max_deg", 0.0, "(0, 180]"), ("tilt_max_deg", 181.0, "(0, 180]"),
    ("omega_max_deg", 0.0, "> 0"), ("omega_max_deg", math.inf, "finite"), ("glideslope_deg", "ten", "number"),
])
def test_out_of_range_values_are_refused_naming_the_field(field, value, needle):
    with pytest.raises(ProblemError) as info:
        sample_problem(SEED, 0).replace(**{field: value})
    assert field in str(info.value) and needle in str(info.value)


def test_the_fields_are_optional_and_round_trip_through_json():
    plain = sample_problem(SEED, 0)
    assert plain.mission_constraints == () and plain.glideslope_deg is None
    mission = plain.replace(**MISSION)
    assert Problem.from_json(mission.to_json()) == mission
    assert mission.mission_constraints == ("glideslope_deg", "tilt_max_deg", "omega_max_deg")
    assert set(json.loads(plain.to_json())) >= set(MISSION)  # null in the file: the paper's problem


@pytest.fixture(scope="module")
def solved():
    """The mission problems of the feasible indices, solved by both routes, and the plain ones."""
    out = []
    for i in (0, 1, 3, 5):
        plain = sample_problem(SEED, i)
        mission = plain.replace(**MISSION)
        out.append((mission, solve(plain), solve(mission), solve(mission, settings=Settings(solver="clarabel-cvxpy"))))
    return out


def test_every_converged_solution_meets_them_at_every_node(solved):
    for mission, _, clarabel, cvxpy in solved:
        for r in (clarabel, cvxpy):
            assert r.converged and r.check.passed
            for name, g in mission_values(r.trajectory.x, mission).items():
                assert g.max() <= CONSTRAINT_TOL, (name, g.max())
                assert r.check.violations[name] <= CONSTRAINT_TOL
            assert r.check.violation_nodes == {}


def test_both_routes_reach_the_same_optimum(solved):
    for _, _, clarabel, cvxpy in solved:
        assert abs(clarabel.t_f - cvxpy.t_f) < 1e-4


def test_they_bind_and_lengthen_the_flight(solved):
    binding = {"glideslope": 0, "omega_max": 0}
    for mission, plain, r, _ in solved:
        g = mission_values(r.trajectory.x, mission)
        binding["omega_max"] += bool(g["omega_max"].max() > -1e-6)
        assert r.t_f >= plain.t_f - 1e-6  # a constraint can only delay the landing
        # a 10 deg cone leaves these approaches free (their closest node keeps ~0.01-0.04 of
        # altitude to spare); a 45 deg cone binds short of the pad
        steep = mission.replace(glideslope_deg=45.0)
        s = solve(steep)
        assert s.converged and s.check.passed and s.t_f >= plain.t_f - 1e-6
        apex_excluded = mission_values(s.trajectory.x, steep)["glideslope"][:-1]  # r = 0 is always on the apex
        binding["glideslope"] += bool(apex_excluded.max() > -1e-6)
    assert binding["glideslope"] >= 2 and binding["omega_max"] >= 2, binding
    # the unconstrained optimum breaks them: the constraints are what changed the solution
    broken = 0
    for mission, plain, _, _ in solved:
        g = mission_values(plain.trajectory.x, mission)
        broken += any(v.max() > 1e-4 for v in g.values())
    assert broken >= 2


def test_the_check_names_the_node_of_a_violation():
    from trajdiffuser.optimizer.check import check_solution

    p = sample_problem(SEED, 0)
    r = solve(p)
    report = check_solution(p.replace(omega_max_deg=20.0), r.trajectory.z, r.t_f)
    assert not report.passed and report.violations["omega_max"] > 1e-3
    k = report.violation_nodes["omega_max"]
    assert np.linalg.norm(r.trajectory.x[10:13, k]) == pytest.approx(np.linalg.norm(r.trajectory.x[10:13], axis=0).max())


@pytest.mark.parametrize("change, needle", [
    ({"glideslope_deg": 80.0}, "glide-slope cone"),  # r0 up 1..4 at up to 2.8 lateral: elevation < 80 deg
    ({"omega_max_deg": 1e-3}, "omega_max_deg"),
    ({"tilt_max_deg": 1e-3}, "tilt_max_deg"),
])
def test_an_initial_state_outside_is_proven_infeasible(change, needle):
    p = sample_problem(SEED, 0).replace(**change)  # T/W 2.6: feasible without the change
    assert sample_problem(SEED, 0).infeasibility_reason() is None
    reason = p.infeasibility_reason()
    assert needle in reason
    r = solve(p)
    assert r.status == "infeasible" and needle in r.reason


def test_land_notes_them_and_still_lands():
    from trajdiffuser.diffusion import TrajDiffuser
    from trajdiffuser.guidance import LandSettings, land

    mission = sample_problem(SEED, 1).replace(**MISSION)
    outcome = land(mission, TrajDiffuser.load(), LandSettings())
    assert outcome.converged and outcome.result.check.passed
    assert set(MISSION) <= set(outcome.out_of_distribution_fields)


def test_the_glideslope_energy_takes_the_problem_s_angle():
    from trajdiffuser.compose.spec import build, parse_spec
    from trajdiffuser.diffusion import TrajDiffuser

    model = TrajDiffuser.load()
    mission = sample_problem(SEED, 1).replace(glideslope_deg=25.0)
    composition = build(parse_spec("product:glideslope"), model, mission, 2)
    assert composition.energy is not None
    with pytest.raises(Exception, match="gamma_deg"):
        build(parse_spec("product:glideslope"), model, sample_problem(SEED, 1), 2)
