"""Files a solve produces: the solution .npz (the trajectory layout plus its status) and the
problem JSON beside it.

Solution .npz arrays:
    z           (17, K) float   the trajectory, rows r(3) v(3) q(4) omega(3) m T(3) (layout.py)
    t_f         ()      float   final time [-]
    converged   ()      bool
    iterations  ()      int     SCvx iterations run
    status      ()      str     converged | infeasible | max_iterations | solver_error | time_limit
    solver      ()      str     conic solver used
    problem     ()      str     the problem as JSON (present when the problem was given)
`Trajectory.load_npz` reads z and t_f of such a file, so a solution is also a warm start.
"""

from __future__ import annotations

from pathlib import Path

from .optimizer import SolveResult
from .problem import Problem


def save_solution(result: SolveResult, path: str | Path, problem: Problem | None = None) -> Path | None:
    """Write `result` as a solution .npz; returns the path, or None when there is no trajectory."""
    if result.trajectory is None:
        return None
    path = Path(path)
    extra = {"converged": result.converged, "iterations": result.iterations,
             "status": result.status, "solver": result.solver}
    if problem is not None:
        extra["problem"] = problem.to_json()
    result.trajectory.save_npz(path, **extra)
    return path


def write_problem(problem: Problem, path: str | Path) -> Path:
    """Write the problem JSON (the format `Problem.load` reads)."""
    path = Path(path)
    path.write_text(problem.to_json() + "\n")
    return path


LAND_OUTPUTS = ("problem.json", "solution.npz", "report.json", "trajectory.png")  # what write_land_outputs may write


def write_land_outputs(outcome, problem: Problem, out_dir: str | Path, plot: bool = False) -> list[Path]:
    """What `land` writes: DIR/problem.json, solution.npz (when there is a trajectory),
    report.json (LandResult.summary()) and, with `plot`, trajectory.png. The figure is asked
    for, not default: drawing it takes longer (~1.2 s with matplotlib's import) than the
    whole landing (~0.05 s) and the rest of the process's start-up."""
    from .jsonio import dumps

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_problem(problem, out / "problem.json")]
    solution = save_solution(outcome.result, out / "solution.npz", problem)
    if solution is not None:
        how = "cold-start fallback" if outcome.fallback else "TrajDiffuser warm start"
        paths.append(solution)
        if plot:
            from .plotting import plot_trajectory

            paths.append(plot_trajectory(outcome.result.trajectory, out / "trajectory.png", problem,
                                         title=f"land: {outcome.result.status} via {how}"))
    report = out / "report.json"
    report.write_text(dumps(outcome.summary(), indent=2) + "\n")
    paths.append(report)
    for name in LAND_OUTPUTS:  # an earlier run's figure or solution must not pass for this run's
        if out / name not in paths:
            (out / name).unlink(missing_ok=True)
    return paths

