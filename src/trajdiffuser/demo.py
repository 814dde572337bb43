"""The built-in demo: one fixed landing problem, solved from a cold start, with its files."""

from __future__ import annotations

import math
from pathlib import Path

from .artifacts import save_solution, write_problem
from .optimizer import Settings, SolveResult, solve
from .plotting import plot_trajectory
from .problem import Problem, euler_to_quaternion

# A moderate divert: 3 units up, lateral offset (1, -1.5), descending and drifting, tilted
# (theta = 10 deg, phi = -15 deg), slowly rotating; thrust-to-weight 2 at ignition.
DEFAULT_PROBLEM = Problem(
    r0=(3.0, 1.0, -1.5),
    v0=(-0.8, -0.3, -0.3),
    q0=euler_to_quaternion(0.0, math.radians(10.0), math.radians(-15.0)),
    omega0=(0.0, 0.1, -0.1),
    m_wet=3.5,
    m_dry=1.0,
    T_min=0.3,
    T_max=7.0,
    delta_max_deg=30.0,
)


def run_demo(out_dir: str | Path, settings: Settings = Settings(),
             problem: Problem = DEFAULT_PROBLEM) -> tuple[SolveResult, dict[str, Path]]:
    """Solve `problem` cold and write out_dir/problem.json, solution.npz, trajectory.png.

    Returns the result and the paths written, by name ("problem", "solution", "plot");
    solution and plot are absent when the solve produced no trajectory.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"problem": write_problem(problem, out / "problem.json")}
    result = solve(problem, None, settings)
    if save_solution(result, out / "solution.npz", problem) is not None:
        paths["solution"] = out / "solution.npz"
        paths["plot"] = plot_trajectory(result.trajectory, out / "trajectory.png", problem,
                                        title=_title(result))
    return result, paths


def _title(result: SolveResult) -> str:
    return f"TrajDiffuser demo: {result.status} in {result.iterations} SCvx iterations ({result.solver})"
