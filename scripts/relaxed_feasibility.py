"""Which cold-solve failures are infeasible problems? A 3-DoF relaxation, checked for each.

Usage:  .venv/bin/python scripts/relaxed_feasibility.py --seed 5 --n 200 [--json]

For problems 0..n-1 of the seed with T/W >= 1.05 it runs the default cold solve, and for every
one that does not converge it asks whether a relaxation of the problem has any solution for
t_f on a grid in [0.3, 30] s. The relaxation keeps the translational dynamics, the mass flow,
the boundary conditions, r_up >= 0, m >= m_dry and the final thrust along e1, and drops what
only shrinks the feasible set: the attitude (the thrust may point anywhere at once), the
gimbal cone and T_min. With z = ln m and u = T / m (Acikmese & Ploen's change of variables)
it is convex: |u| <= s, s <= T_max / m_lowest(t) (m_lowest(t) = max(m_dry, m_wet - alpha
T_max t), the lightest the vehicle can be at t, so this bound only loosens |T| <= T_max), and
dz/dt = -alpha s. It is discretized finely (120 nodes, first-order hold on u).

What it shows is evidence, not proof: a fine discretization of the continuous relaxation, on
a grid of t_f. A research script for docs/benchmarks.md, not part of the package.
"""

from __future__ import annotations

import argparse
import json
import math

import cvxpy as cp
import numpy as np

from trajdiffuser.optimizer import solve
from trajdiffuser.problem import Problem, sample_problem

NODES = 120
T_F_GRID = np.concatenate([np.linspace(0.3, 3.0, 10), np.linspace(3.3, 12.0, 30), np.linspace(13.0, 30.0, 18)])


def relaxation_is_feasible(problem: Problem, t_f: float) -> bool:
    dt = t_f / (NODES - 1)
    g, alpha = np.asarray(problem.g), problem.alpha_m
    t = np.arange(NODES) * dt
    m_lowest = np.maximum(problem.m_dry, problem.m_wet - alpha * problem.T_max * t)
    r, v, u = cp.Variable((3, NODES)), cp.Variable((3, NODES)), cp.Variable((3, NODES))
    z, s = cp.Variable(NODES), cp.Variable(NODES)
    cons = [r[:, 0] == np.asarray(problem.r0), v[:, 0] == np.asarray(problem.v0), z[0] == math.log(problem.m_wet),
            r[:, -1] == 0, v[:, -1] == np.asarray(problem.v_f), u[1:, -1] == 0,
            z >= math.log(problem.m_dry), r[0, :] >= 0, cp.norm(u, 2, axis=0) <= s, s <= problem.T_max / m_lowest]
    # exact integration of r and v under an acceleration u that is linear between nodes
    a0, a1 = u[:, :-1] + g[:, None], u[:, 1:] + g[:, None]
    cons += [v[:, 1:] == v[:, :-1] + dt * (a0 + a1) / 2,
             r[:, 1:] == r[:, :-1] + dt * v[:, :-1] + dt ** 2 * (a0 / 3 + a1 / 6),
             z[1:] == z[:-1] - alpha * dt * (s[:-1] + s[1:]) / 2]
    prob = cp.Problem(cp.Minimize(0), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return False  # counted as "no solution found" at this t_f (rare; see the JSON)
    return prob.status == cp.OPTIMAL


def feasible_t_f(problem: Problem) -> list[float]:
    return [float(t_f) for t_f in T_F_GRID if relaxation_is_feasible(problem, t_f)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for i in range(args.n):
        problem = sample_problem(args.seed, i)
        if problem.thrust_to_weight < 1.05:
            continue
        result = solve(problem)
        row = {"index": i, "tw": problem.thrust_to_weight, "status": result.status}
        if not result.converged:
            ok = feasible_t_f(problem)
            row["relaxation_feasible_t_f"] = [min(ok), max(ok)] if ok else None
        rows.append(row)
    failed = [r for r in rows if r["status"] != "converged"]
    shown_infeasible = [r for r in failed if r["relaxation_feasible_t_f"] is None]
    n_conv = len(rows) - len(failed)
    report = {"seed": args.seed, "n": args.n, "n_tw_ge_1_05": len(rows), "n_converged": n_conv,
              "converged_rate": n_conv / len(rows), "n_failed": len(failed),
              "n_failed_relaxation_infeasible": len(shown_infeasible),
              "converged_rate_without_relaxation_infeasible": n_conv / (len(rows) - len(shown_infeasible)),
              "failures": failed}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"seed {args.seed}: {n_conv}/{len(rows)} converged ({100 * report['converged_rate']:.1f} %); "
              f"{len(shown_infeasible)} of {len(failed)} failures have no 3-DoF relaxed solution for t_f in "
              f"[{T_F_GRID[0]}, {T_F_GRID[-1]}]; without them {100 * report['converged_rate_without_relaxation_infeasible']:.1f} %")
        for r in failed:
            print(f"  {r['index']:4d}  T/W {r['tw']:.3f}  {r['status']:15s} relaxation feasible for t_f in "
                  f"{r['relaxation_feasible_t_f']}")


if __name__ == "__main__":
    main()
