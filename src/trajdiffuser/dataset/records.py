"""One dataset record: a sampled problem, how its solve went, and (if converged) its trajectory.

A record is a plain dict of numpy values so that it crosses process (and Ray) boundaries
cheaply. `solve_task` is the unit of work every executor runs: it rebuilds problem `index` of
the root seed from the sampler, so the same task gives the same record wherever it runs.

Per-record problem fields are the sampled ones (PROBLEM_FIELDS, 22 numbers); everything that
is constant across a store (K, the constants of Table algorithm_settings, the STC option) is
kept once, in the store's metadata, as the "problem template".
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..layout import N_ROWS, R, V
from ..layout import T as T_ROWS
from ..problem import Distribution, Problem, StcAoa, sample_problem

# sampled fields of a problem, in column order of the store's `problem` array
PROBLEM_VECTOR_FIELDS: tuple[tuple[str, int], ...] = (
    ("r0", 3), ("v0", 3), ("q0", 4), ("omega0", 3), ("m_wet", 1), ("m_dry", 1),
    ("T_min", 1), ("T_max", 1), ("delta_max_deg", 1), ("v_f", 3))
PROBLEM_COLUMNS: tuple[str, ...] = tuple(
    name if size == 1 else f"{name}[{i}]" for name, size in PROBLEM_VECTOR_FIELDS for i in range(size))
N_PROBLEM = len(PROBLEM_COLUMNS)  # 22
DRAG_ROWS: tuple[str, ...] = ("r", "v", "T")  # the layout groups the 3-DoF drag model defines

# status codes of the store's `status` array; the first four are the optimizer's own
STATUS_CODES: dict[str, int] = {"converged": 0, "infeasible": 1, "max_iterations": 2, "solver_error": 3,
                                "time_limit": 4, "crashed": 5}
STATUS_NAMES: dict[int, str] = {v: k for k, v in STATUS_CODES.items()}
# how a record's solve started (the store's `start` array): cold, from the model's warm start,
# or cold after the warm start did not converge
START_CODES: dict[str, int] = {"cold": 0, "warm": 1, "cold_fallback": 2}
START_NAMES: dict[int, str] = {v: k for k, v in START_CODES.items()}


@dataclass(frozen=True)
class Task:
    """Solve problem `index` of `root_seed` drawn from `distribution`."""

    root_seed: int
    index: int
    distribution: dict  # Distribution fields
    settings: dict  # optimizer Settings fields
    stc_aoa: dict | None  # StcAoa fields, or None
    K: int
    drag: dict | None = None  # DragPD fields: simulate the 3-DoF drag model instead of solving
    warm_start: tuple[np.ndarray, float] | None = None  # (z 17 x K, t_f) from a source of initial guesses (guesses.py)


def problem_to_vector(problem: Problem) -> np.ndarray:
    d = problem.to_dict()
    return np.concatenate([np.atleast_1d(np.asarray(d[name], dtype=float)) for name, _ in PROBLEM_VECTOR_FIELDS])


def problem_from_vector(vector: np.ndarray, template: dict[str, Any]) -> Problem:
    """Rebuild a Problem from a stored row and the store's problem template."""
    d = dict(template)
    col = 0
    for name, size in PROBLEM_VECTOR_FIELDS:
        values = [float(x) for x in vector[col:col + size]]
        d[name] = values[0] if size == 1 else values
        col += size
    return Problem.from_dict(d)


def task_problem(task: Task) -> Problem:
    problem = sample_problem(task.root_seed, task.index, Distribution(**_tuples(task.distribution)))
    changes: dict[str, Any] = {"K": task.K}
    if task.stc_aoa is not None:
        changes["stc_aoa"] = StcAoa(**task.stc_aoa)
    return problem.replace(**changes)


def empty_record(index: int, K: int, problem: Problem | None = None, status: str = "crashed",
                 wall_s: float = math.nan) -> dict[str, Any]:
    """A record with no trajectory (used for failures the solver itself could not report)."""
    return {
        "index": np.int64(index),
        "problem": problem_to_vector(problem) if problem is not None else np.full(N_PROBLEM, np.nan),
        "status": np.int8(STATUS_CODES[status]),
        "iterations": np.int16(0),
        "t_f": np.float64(np.nan),
        "wall_s": np.float64(wall_s),
        "z": np.full((N_ROWS, K), np.nan),
        "start": np.int8(START_CODES["cold"]),
    }


def solve_task(task: Task) -> dict[str, Any]:
    """Sample, solve and package one record (runs in a worker). With a warm start, SCvx starts
    from it, and from the cold start if that does not converge (as `land` falls back), so a
    warm-started store converges wherever a cold one would have the chance to."""
    from ..layout import Trajectory
    from ..optimizer import Settings, solve  # imported here: workers pay the import, not the parent

    if task.drag is not None:
        return simulate_task(task)
    t0 = time.perf_counter()
    problem = task_problem(task)
    settings = Settings(**task.settings)
    start, iterations = "cold", 0
    if task.warm_start is not None and problem.infeasibility_reason() is None:
        z, t_f = task.warm_start
        result = solve(problem, warm_start=Trajectory(np.asarray(z, dtype=float), float(t_f)), settings=settings)
        start = "warm"
        if not result.converged:
            iterations, start = result.iterations, "cold_fallback"
            result = solve(problem, settings=settings)
    else:
        result = solve(problem, settings=settings)
    record = empty_record(task.index, task.K, problem, result.status, wall_s=time.perf_counter() - t0)
    record["iterations"] = np.int16(iterations + result.iterations)  # all SCvx iterations spent on it
    record["start"] = np.int8(START_CODES[start])
    if result.converged:
        record["t_f"] = np.float64(result.t_f)
        record["z"] = np.asarray(result.trajectory.z, dtype=np.float64)
    return record


def simulate_task(task: Task) -> dict[str, Any]:
    """A record of the 3-DoF drag model (dynamics.simulate_drag_pd) from problem `index`'s r0
    and v0. Only the rows the model defines (r, v, T; DRAG_ROWS) are filled, the others are
    NaN; status "converged" means "has a trajectory", t_f is the model's fixed horizon."""
    from ..dynamics import DragPD, simulate_drag_pd

    t0 = time.perf_counter()
    problem = task_problem(task)
    params = DragPD(**_tuples(task.drag))
    r, v, T = simulate_drag_pd(np.asarray(problem.r0)[None], np.asarray(problem.v0)[None], params)
    record = empty_record(task.index, task.K, problem, "converged")
    record["z"][R], record["z"][V], record["z"][T_ROWS] = r[0], v[0], T[0]
    record["t_f"] = np.float64(params.t_f)
    record["wall_s"] = np.float64(time.perf_counter() - t0)
    return record


def settings_dict(settings) -> dict[str, Any]:
    return dataclasses.asdict(settings)


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
