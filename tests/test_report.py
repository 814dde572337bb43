"""`trajdiffuser report --budget small` with the shipped model: every section, one HTML page."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajdiffuser.cli import main


def test_small_report_regenerates_everything(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", "--out", str(out), "--budget", "small"]) == 0
    results = json.loads((out / "report.json").read_text())
    assert set(results) >= {"solve", "warmstart", "samples", "optimality", "runtime", "machine", "model"}
    assert results["warmstart"]["warm"]["converged_rate"] is not None
    assert results["warmstart"]["ratios"]["wall_paired_median"] > 0
    assert results["model"]["dataset"]["root_seed"] == 1  # the shipped model; held-out seed is 2
    html = (out / "report.html").read_text()
    for heading in ("Does the warm start pay?", "Sample quality", "Degree of optimality", "Runtime"):
        assert heading in html
    assert "paper" in html and "data:image/png;base64," in html  # self-contained, with the paper's numbers
    for png in ("runtime.png", "samples/dynamics_violation.png", "samples/comparison.png"):
        assert (out / png).stat().st_size > 0


def test_the_problem_a_sample_poses_has_no_roll_rate():
    """A network leaves ~1e-3 rad/s of roll rate at node 0, which no thrust can remove: kept, it
    made all 50 paper-protocol problems infeasible (each stalled 50 SCvx iterations)."""
    from trajdiffuser.evaluate.paper import WIDEST_BOUNDS, problem_from_sample
    from trajdiffuser.problem import sample_problem

    p = sample_problem(0, 1)
    z = np.zeros((17, p.K))
    z[:, 0] = [*p.r0, *p.v0, *(1.01 * np.asarray(p.q0)), 1e-3, *p.omega0[1:], p.m_wet, 5.0, 0.0, 0.0]
    assert p.replace(omega0=(1e-3, *p.omega0[1:])).infeasibility_reason() is not None
    posed = problem_from_sample(z)
    assert posed.omega0 == (0.0, *p.omega0[1:]) and posed.infeasibility_reason() is None
    assert np.linalg.norm(posed.q0) == pytest.approx(1.0)
    assert posed.T_max == WIDEST_BOUNDS["T_max"] and posed.delta_max_deg == WIDEST_BOUNDS["delta_max_deg"]


def test_evaluate_optimality_cli(capsys):
    assert main(["evaluate", "optimality", "--n", "2", "--protocol", "paper-vehicle", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert "widest-bound vehicle" in r["protocol"] and r["n_samples"] == 2
    assert set(r["table"]) == {"M", "Z", "X", "Y", "Vz", "Vx", "Vy", "q0", "q1", "q2", "q3", "wx", "wy", "Tz", "Tx", "Ty"}
    assert main(["evaluate", "optimality", "--project", "2"]) == 2
    assert "--protocol conditional" in capsys.readouterr().err


def test_a_two_stage_draw_poses_the_problem_with_ddim_and_draws_the_trajectory_for_it():
    """The paper's protocol with another sampler: the DDIM sample's node 0 poses the problem,
    and the trajectory whose MSE counts is the distilled sampler's for that problem."""
    from trajdiffuser.diffusion import TrajDiffuser
    from trajdiffuser.evaluate.paper import _redrawn, problem_from_sample

    model = TrajDiffuser.load()
    drawn = model.sample(None, n=2, seed=3)
    cases = _redrawn(model, [(None, z, t) for z, t in zip(drawn.z, drawn.t_f)], "distilled", None, 3)
    for i, ((problem, z, t_f), z_ddim) in enumerate(zip(cases, drawn.z)):
        assert problem == problem_from_sample(z_ddim)
        state0 = np.array([*problem.r0, *problem.v0, *problem.q0, *problem.omega0, problem.m_wet])
        np.testing.assert_allclose(z[:14, 0], state0, atol=1e-5)  # drawn for the posed problem
        np.testing.assert_allclose(z, model.sample(problem, n=1, sampler="distilled", seed=3 + i).z[0])
        assert not np.allclose(z, z_ddim) and t_f > 0
