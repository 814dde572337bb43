"""The built-in demo: the main job (`land`) on one fixed landing problem with the shipped
model, compared with a cold start, and its files."""

from __future__ import annotations

import math
from pathlib import Path

from .artifacts import write_land_outputs
from .guidance import LandResult, LandSettings, land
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


def run_demo(out_dir: str | Path, settings: LandSettings = LandSettings(), problem: Problem = DEFAULT_PROBLEM,
             model=None) -> tuple[LandResult, list[Path]]:
    """land() `problem` with the shipped model (or `model`), with a cold solve for comparison;
    write out_dir/problem.json, solution.npz, trajectory.png, report.json. Returns the outcome
    and the paths written."""
    outcome = land(problem, model, settings, compare=True)
    return outcome, write_land_outputs(outcome, problem, out_dir, plot=True)
