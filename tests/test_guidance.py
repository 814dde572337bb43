"""land(): sample -> rank -> warm-started solve -> fallback; its CLI and outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajdiffuser.cli import main
from trajdiffuser.diffusion.model import SampleResult
from trajdiffuser.guidance import LandSettings, land, out_of_distribution, warm_start_score
from trajdiffuser.optimizer import solve
from trajdiffuser.problem import Problem, sample_problem


class PerturbedSolutions:
    """A stand-in for the model in tests of land()'s ranking and fallback logic: its samples
    are the optimizer's own solution with noise of growing size (sample 0 the noisiest), so the
    right ranking is known. The real model's warm starts are measured by `bench warmstart`."""

    K = 20

    def __init__(self, solution, scales):
        self.solution, self.scales = solution, scales

    def warm_up(self, problem=None, n=8):  # nothing to set up
        pass

    def sample(self, problem, n, steps=None, sampler="ddim", seed=0, project=0, guidance=None, spacing=None,
               guidance_below=None):
        rng = np.random.default_rng(seed)
        z = np.stack([self.solution.z + s * rng.normal(size=self.solution.z.shape) for s in self.scales[:n]])
        z[:, :14, 0] = problem.x0
        return SampleResult(z, np.full(n, self.solution.t_f), 0.0, sampler, steps or 20, True)

    def project_one(self, problem, z, t_f, iterations):  # TrajDiffuser.project_one with unit weights
        from trajdiffuser.projection import project_onto_dynamics

        out = project_onto_dynamics(problem, z, float(t_f), iterations)
        return out.z, out.t_f


@pytest.fixture(scope="module")
def problem_and_solution():
    problem = sample_problem(3, 1)
    return problem, solve(problem).trajectory


def test_score_ranks_closer_guesses_first(problem_and_solution):
    problem, sol = problem_and_solution
    assert warm_start_score(problem, sol.z, sol.t_f) < 1e-4  # a solution: ~no defect, no violation
    model = PerturbedSolutions(sol, [0.3, 0.1, 0.01])
    s = model.sample(problem, 3)
    scores = [warm_start_score(problem, z, t) for z, t in zip(s.z, s.t_f)]
    assert scores[2] < scores[1] < scores[0]
    assert warm_start_score(problem, sol.z, -1.0) == float("inf")


def test_land_warm_starts_from_the_best_sample(problem_and_solution):
    problem, sol = problem_and_solution
    outcome = land(problem, PerturbedSolutions(sol, [0.3, 0.1, 0.01]), LandSettings(samples=3), compare=True)
    assert outcome.converged and not outcome.fallback
    assert outcome.tried[0]["sample"] == 2  # the least perturbed
    assert outcome.result.check.passed
    assert outcome.cold is not None and outcome.cold.converged
    assert outcome.result.iterations < outcome.cold.iterations


def test_land_projects_the_tried_sample_onto_the_dynamics(problem_and_solution):
    problem, sol = problem_and_solution
    model = PerturbedSolutions(sol, [0.05])
    raw = land(problem, model, LandSettings(samples=1, project=0))
    projected = land(problem, model, LandSettings(samples=1, project=2))
    assert raw.converged and projected.converged and projected.sampling["project"] == 2
    assert projected.tried[0]["project_s"] > 0 and raw.tried[0]["project_s"] == 0
    assert abs(projected.result.t_f - raw.result.t_f) < 1e-4  # the same optimum
    from trajdiffuser.evaluate.metrics import node_defects
    from trajdiffuser.guidance import _warm_start

    sample = model.sample(problem, 1)
    guess, _ = _warm_start(problem, model, sample.z[0], float(sample.t_f[0]), 2)
    before = np.abs(node_defects(sample.z[0], sample.t_f[0], problem)).sum()
    assert np.abs(node_defects(guess.z, guess.t_f, problem)).sum() < 0.5 * before  # two steps, unit weights


def test_land_reports_start_up_apart_from_the_landing(problem_and_solution):
    """Once-per-process work (model load, subproblem set-up, kernel load) is startup_s; the
    landing's wall_s holds its sampling and solves."""
    problem, sol = problem_and_solution
    s = land(problem, PerturbedSolutions(sol, [0.01]), LandSettings(samples=1)).summary()
    assert s["startup_s"] > 0 and s["converged"]
    assert s["sample_s"] + s["solve_s"] <= s["wall_s"] < s["sample_s"] + s["solve_s"] + 0.05


def test_land_falls_back_to_a_cold_start(problem_and_solution):
    problem, sol = problem_and_solution
    outcome = land(problem, PerturbedSolutions(sol, [1e3, 1e3]), LandSettings(samples=2, tries=1))
    assert outcome.fallback and outcome.converged and not outcome.result.warm_start
    assert outcome.result.check.passed
    assert len(outcome.tried) == 1 and outcome.tried[0]["status"] != "converged"


def test_a_problem_of_another_K_lands_cold_unless_a_composition_was_asked_for(problem_and_solution):
    """The model draws K = 20 only: land goes straight to the cold start, but a composition (or
    an MCMC sampler) asked for is refused (diffusion.model.check_problem_shape), as is drawing one."""
    from trajdiffuser.compose import draw
    from trajdiffuser.errors import UserError

    problem, sol = problem_and_solution
    other = problem.replace(K=15)
    outcome = land(other, PerturbedSolutions(sol, [0.0]), LandSettings(samples=1, tries=1))
    assert outcome.fallback and "K" in outcome.out_of_distribution_fields and outcome.scores == []
    with pytest.raises(UserError, match="compose / sampling: the model was trained with K = 20 nodes; the problem has K = 15"):
        land(other, PerturbedSolutions(sol, [0.0]), LandSettings(samples=1, tries=1, compose={"energy": "model"}))
    with pytest.raises(UserError, match="trained with K = 20 nodes; the problem has K = 15"):
        draw(PerturbedSolutions(sol, [0.0]), other, 1, compose={"energy": "model"})


def test_infeasible_problem_is_refused_without_sampling():
    problem = sample_problem(3, 0)  # T/W 0.85
    outcome = land(problem, model=object())  # the model is never touched
    assert outcome.result.status == "infeasible" and not outcome.converged and outcome.scores == []


def test_out_of_distribution_fields_are_named():
    p = sample_problem(3, 1)
    assert out_of_distribution(p) == []
    far = p.replace(r0=(8.0, 0.0, 0.0), T_max=15.0)
    assert set(out_of_distribution(far)) == {"r0[up]", "T_max"}


def test_land_cli_writes_everything(small_store, tmp_path, capsys):
    from test_diffusion import TINY_NET
    from trajdiffuser.diffusion.train import TrainConfig, Trainer

    model_dir = tmp_path / "model"
    Trainer(TrainConfig(data=str(small_store.path), out=str(model_dir), steps=4, batch=4, net=TINY_NET)).run()
    problem_path = tmp_path / "p.json"
    problem_path.write_text(sample_problem(3, 1).replace(r0=(6.0, 0.0, 0.0)).to_json())
    out = tmp_path / "land"
    code = main(["land", str(problem_path), "--model", str(model_dir), "--samples", "4", "--out", str(out), "--json",
                 "--plot"])
    summary = json.loads(capsys.readouterr().out)
    assert code == (0 if summary["converged"] else 1)
    for key in ("status", "converged", "iterations", "t_f", "sample_s", "solve_s", "wall_s", "fallback"):
        assert key in summary
    assert summary["in_distribution"] is False and summary["out_of_distribution_fields"] == ["r0[up]"]
    assert {p.name for p in out.iterdir()} >= {"solution.npz", "report.json", "problem.json", "trajectory.png"}
    assert json.loads((out / "report.json").read_text())["status"] == summary["status"]
    assert Problem.load(out / "problem.json") == Problem.load(problem_path)
    assert main(["land", str(problem_path), "--model", str(tmp_path / "missing"), "--out", str(tmp_path / "land2")]) == 2
    assert "no such model directory" in capsys.readouterr().err
