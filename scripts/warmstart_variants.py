"""`land` with several warm-start settings against the cold solve, problem by problem, so that
every variant shares the machine's minutes: the evidence for guidance.py's defaults
(sampler, samples, projection). Held-out problems (seed 2 by default; the model is trained on
seed 1). Prints one JSON object: per variant the converged count, median iterations, median
sampling and wall time, and the median over problems of warm / cold wall.

    .venv/bin/python scripts/warmstart_variants.py [--n 50] [--seed 2] \
        [--variants distilled:16:0,distilled:16:2,ddim:8:0]      # sampler:samples:projection steps
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from trajdiffuser.bench import machine_info
from trajdiffuser.diffusion import TrajDiffuser
from trajdiffuser.guidance import LandSettings, land
from trajdiffuser.optimizer import solve
from trajdiffuser.problem import sample_problem


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--model", default=None)
    ap.add_argument("--variants", default="distilled:16:0,distilled:16:2,distilled:8:0,ddim:8:0")
    args = ap.parse_args()
    model = TrajDiffuser.load(args.model)
    variants = {}
    for spec in args.variants.split(","):
        sampler, samples, project = spec.split(":")
        variants[spec] = LandSettings(sampler=sampler, samples=int(samples), project=int(project))
    warm_up = sample_problem(args.seed, 1)
    solve(warm_up)
    for settings in variants.values():
        land(warm_up, model, settings)
    rows = {name: [] for name in ["cold", *variants]}
    for i in range(args.n):
        problem = sample_problem(args.seed, i)
        if problem.thrust_to_weight < 1:
            continue
        cold = solve(problem)
        rows["cold"].append({"converged": cold.converged, "iterations": cold.iterations, "wall_s": cold.wall_s,
                             "sample_s": 0.0})
        for name, settings in variants.items():
            out = land(problem, model, settings)
            rows[name].append({"converged": out.converged, "iterations": out.summary()["iterations_total"],
                               "wall_s": out.wall_s, "sample_s": out.sample_s, "fallback": out.fallback})
    cold_wall = np.array([r["wall_s"] for r in rows["cold"]])
    report = {"n": args.n, "seed": args.seed, "machine": machine_info(), "variants": {}}
    for name, rs in rows.items():
        ok = [r for r in rs if r["converged"]]
        report["variants"][name] = {
            "converged": len(ok), "of": len(rs),
            "iterations_median": float(np.median([r["iterations"] for r in ok])),
            "iterations_mean": float(np.mean([r["iterations"] for r in ok])),
            "sample_median_s": float(np.median([r["sample_s"] for r in rs])),
            "wall_median_s": float(np.median([r["wall_s"] for r in ok])),
            "wall_paired_median_vs_cold": float(np.median(np.array([r["wall_s"] for r in rs]) / cold_wall)),
            "fallbacks": sum(bool(r.get("fallback")) for r in rs)}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
