"""The command line, run as a user runs it (a subprocess): exit codes, one-line errors without a
traceback, the --json summary, and the files it writes.

Exit codes: 0 converged, 1 ran but did not converge, 2 user error.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trajdiffuser.layout import Trajectory
from trajdiffuser.problem import Problem, sample_problem

SEED, INDEX = 0, 1  # T/W = 1.88; converges in ~20 iterations
SUMMARY_KEYS = {"status", "converged", "iterations", "t_f", "m_final", "wall_s"}
SCRIPT = Path(sys.executable).parent / "trajdiffuser"


def run(*args: str | os.PathLike, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "trajdiffuser.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=timeout)


def assert_user_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit code 2, one line on stderr naming what is wrong, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def problem_file(workdir) -> Path:
    path = workdir / "problem.json"
    path.write_text(sample_problem(SEED, INDEX).to_json())
    return path


@pytest.fixture(scope="module")
def solved(workdir, problem_file):
    """One `solve --json --out --plot` run, shared by the tests that read its outputs."""
    out, plot = workdir / "sol.npz", workdir / "sol.png"
    proc = run("solve", problem_file, "--json", "--out", out, "--plot", plot)
    return proc, out, plot


def bad_problem(workdir: Path, name: str, edit) -> Path:
    d = sample_problem(SEED, INDEX).to_dict()
    edit(d)
    path = workdir / name
    path.write_text(json.dumps(d))
    return path


# ---------------------------------------------------------------------------------------
# problem
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed,index", [(0, 3), (7, 0)])
def test_problem_prints_the_sampled_problem(seed, index):
    proc = run("problem", "--seed", seed, "--index", index)
    assert proc.returncode == 0, proc.stderr
    assert Problem.from_json(proc.stdout) == sample_problem(seed, index)


def test_problem_negative_index():
    proc = run("problem", "--seed", 0, "--index", -1)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


# ---------------------------------------------------------------------------------------
# solve
# ---------------------------------------------------------------------------------------

def test_solve_json_summary(solved):
    proc, _, _ = solved
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    text = proc.stdout.strip()
    assert "\n" not in text  # one object, one line
    summary = json.loads(text)
    assert isinstance(summary, dict) and SUMMARY_KEYS <= set(summary)
    assert summary["status"] == "converged" and summary["converged"] is True
    assert isinstance(summary["iterations"], int) and summary["iterations"] >= 1
    assert summary["t_f"] > 0 and summary["m_final"] > 0 and summary["wall_s"] > 0


def test_solve_matches_the_library(solved):
    from trajdiffuser.optimizer import solve

    proc, out, _ = solved
    summary = json.loads(proc.stdout)
    r = solve(sample_problem(SEED, INDEX))
    assert summary["t_f"] == pytest.approx(r.t_f, rel=1e-9)
    assert summary["m_final"] == pytest.approx(r.m_final, rel=1e-9)
    assert summary["iterations"] == r.iterations
    sol = Trajectory.load_npz(out)
    assert np.abs(sol.z - r.trajectory.z).max() <= 1e-8


def test_solve_writes_solution_and_plot(solved):
    proc, out, plot = solved
    assert proc.returncode == 0
    with np.load(out, allow_pickle=False) as data:
        assert data["z"].shape == (17, 20)
        assert bool(data["converged"]) is True
        assert str(data["status"]) == "converged"
        assert float(data["t_f"]) == pytest.approx(json.loads(proc.stdout)["t_f"], rel=1e-12)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_solve_warm_start_from_solution_file(solved, problem_file):
    """--init takes a solution file (human-readable output this time)."""
    proc0, out, _ = solved
    proc = run("solve", problem_file, "--init", out)
    assert proc.returncode == 0, proc.stderr
    assert "converged" in proc.stdout and "warm start" in proc.stdout
    assert "t_f" in proc.stdout


def test_solve_infeasible_exits_1(workdir):
    path = bad_problem(workdir, "weak.json", lambda d: d.update(T_max=0.5 * d["m_wet"], T_min=0.1))
    proc = run("solve", path, "--json")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["status"] == "infeasible" and summary["converged"] is False
    assert summary["t_f"] is None  # NaN is not JSON
    assert "thrust-to-weight" in summary["reason"]


# ---------------------------------------------------------------------------------------
# user errors: exit 2, one line, no traceback
# ---------------------------------------------------------------------------------------

def test_missing_problem_file(workdir):
    assert_user_error(run("solve", workdir / "nope.json"), "nope.json")


def test_unknown_key_is_named_with_a_suggestion(workdir):
    path = bad_problem(workdir, "typo.json", lambda d: d.update(T_mx=d.pop("T_max")))
    assert_user_error(run("solve", path), "T_mx", "T_max")


def test_T_min_above_T_max(workdir):
    path = bad_problem(workdir, "tmin.json", lambda d: d.update(T_min=d["T_max"] + 1.0))
    assert_user_error(run("solve", path), "T_min", "T_max")


def test_missing_required_key(workdir):
    path = bad_problem(workdir, "noq.json", lambda d: d.pop("q0"))
    assert_user_error(run("solve", path), "q0")


def test_invalid_json(workdir):
    path = workdir / "broken.json"
    path.write_text('{"r0": [1, 2, 3],')
    assert_user_error(run("solve", path), "JSON")


def test_missing_init_file(workdir, problem_file):
    assert_user_error(run("solve", problem_file, "--init", workdir / "noguess.npz"), "noguess.npz")


def test_init_with_wrong_K(workdir, problem_file):
    guess = workdir / "k10.npz"
    np.savez(guess, z=np.ones((17, 10)), t_f=3.0)
    assert_user_error(run("solve", problem_file, "--init", guess), "K")


def test_output_folder_missing(workdir, problem_file):
    assert_user_error(run("solve", problem_file, "--out", workdir / "no" / "such" / "sol.npz"), "sol.npz")


def test_unknown_solver_is_a_usage_error(problem_file):
    proc = run("solve", problem_file, "--solver", "mosek")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "mosek" in proc.stderr


def test_no_command_is_a_usage_error():
    proc = run()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


# ---------------------------------------------------------------------------------------
# demo, entry point
# ---------------------------------------------------------------------------------------

@pytest.mark.slow
def test_demo_lands_with_the_shipped_model(workdir):
    out = workdir / "demo"
    proc = run("demo", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "TrajDiffuser warm start" in proc.stdout and "cold start" in proc.stdout
    for name in ("problem.json", "solution.npz", "trajectory.png", "report.json"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["converged"] and not report["fallback"] and report["in_distribution"]
    p = Problem.load(out / "problem.json")
    sol = Trajectory.load_npz(out / "solution.npz")
    assert sol.K == p.K and sol.z[:14, 0] == pytest.approx(p.x0, abs=1e-9)


@pytest.mark.skipif(not SCRIPT.exists(), reason="console script not installed")
def test_console_script_entry_point():
    proc = subprocess.run([str(SCRIPT), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "trajdiffuser" in proc.stdout


def test_main_is_callable_in_process(capsys):
    from trajdiffuser.cli import main

    assert main(["problem", "--seed", "0", "--index", "2"]) == 0
    assert Problem.from_json(capsys.readouterr().out) == sample_problem(0, 2)


def test_land_help_states_the_sampling_default():
    from trajdiffuser.guidance import DEFAULT_LAND_STEPS

    out = subprocess.run([sys.executable, "-m", "trajdiffuser", "land", "--help"], capture_output=True, text=True)
    assert f"{DEFAULT_LAND_STEPS} DDIM steps" in " ".join(out.stdout.split())


def test_evaluate_optimality_prints_where_the_thrust_error_comes_from(capsys):
    """The paper protocol's table comes with the samples' and optima's mean |T| and t_f, the same
    figures as its JSON; optima posed with the widest bounds fly within them."""
    from trajdiffuser.cli import main
    from trajdiffuser.evaluate.paper import WIDEST_BOUNDS

    args = ["evaluate", "optimality", "--n", "3", "--seed", "20261369"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert main(args + ["--json"]) == 0
    tt = json.loads(capsys.readouterr().out)["thrust_and_time"]
    assert (WIDEST_BOUNDS["T_min"] - 1e-6 <= tt["thrust_norm_optimum_mean"] <= WIDEST_BOUNDS["T_max"] + 1e-6
            and tt["thrust_norm_sample_mean"] > 0)
    line = next(row for row in text.splitlines() if row.startswith("mean |T|, t_f"))
    assert (f"samples {tt['thrust_norm_sample_mean']:.2f}, {tt['t_f_sample_mean']:.2f};" in line
            and f"optima {tt['thrust_norm_optimum_mean']:.2f}, {tt['t_f_optimum_mean']:.2f}" in line
            and f"t_f median ratio {tt['t_f_ratio_median']:.2f}" in line)
