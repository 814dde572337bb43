"""The paper's experiments, reproduced: degree of optimality (Table 4) and runtime (Figure
10). Each returns a JSON-friendly dict with the paper's numbers beside ours.

Variable names of the paper's table map to this project's rows as: Z, X, Y = r_up, r_2, r_3;
Vz, Vx, Vy = v_up, v_2, v_3; wx, wy = omega_2, omega_3 (the rates the paper lists); Tz, Tx,
Ty = T_1 (body thrust axis), T_2, T_3; M = mass.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from ..layout import CONTROL, Trajectory
from ..optimizer import solve
from ..problem import Problem, sample_problem
from ..threads import limited

PAPER_MSE = {"M": 0.61, "Z": 4.50, "X": 0.47, "Y": 0.68, "Vz": 0.99, "Vx": 0.54, "Vy": 0.65, "q0": 0.60,
             "q1": 0.057, "q2": 0.30, "q3": 0.25, "wx": 3.56, "wy": 2.25, "Tz": 11.1, "Tx": 9.56, "Ty": 13.7}
PAPER_ROWS = {"M": 13, "Z": 0, "X": 1, "Y": 2, "Vz": 3, "Vx": 4, "Vy": 5, "q0": 6, "q1": 7, "q2": 8, "q3": 9,
              "wx": 11, "wy": 12, "Tz": 14, "Tx": 15, "Ty": 16}
PAPER_RUNTIME_S = {"diffusion": {1: 2.5, 10: 3.9, 50: 4.8, 100: 45.0},
                   "optimizer": {1: 4.2, 10: 29.0, 50: 148.0, 100: 315.0}}
# "The warm-started optimizer used the widest bounds" of the sampling distribution
WIDEST_BOUNDS = {"m_dry": 0.1, "T_min": 0.01, "T_max": 10.0, "delta_max_deg": 90.0}


def problem_from_sample(z: np.ndarray, template: Problem | None = None) -> Problem:
    """The problem a sample poses: its node-0 state as initial condition, widest bounds.

    The sample's q is normalized and its roll rate (about the thrust axis, body e1) set to 0:
    the distribution has none, and the thrust cannot change it, so the ~1e-3 rad/s a network
    leaves there would make every such problem infeasible (feasibility.conserved_roll_rate)."""
    q0 = z[6:10, 0] / np.linalg.norm(z[6:10, 0])
    omega0 = [0.0, float(z[11, 0]), float(z[12, 0])]
    base = template.to_dict() if template is not None else {}
    base.update({"r0": z[0:3, 0].tolist(), "v0": z[3:6, 0].tolist(), "q0": q0.tolist(),
                 "omega0": omega0, "m_wet": float(z[13, 0]), **WIDEST_BOUNDS})
    base.setdefault("stc_aoa", None)
    return Problem.from_dict(base)


def widest_bound_vehicle() -> Problem:
    """A problem whose vehicle limits are the widest bounds (its boundary values are unused:
    it conditions samples on the vehicle only)."""
    return sample_problem(0, 1).replace(**WIDEST_BOUNDS)


@limited()
def degree_of_optimality(model, n: int = 50, seed: int = 0, steps: int | None = None,
                         conditional_seed: int | None = None, project: int = 0,
                         vehicle: bool = False, sampler: str = "ddim",
                         guidance_below: int | None = None, data: bool = False) -> dict[str, Any]:
    """MSE and its std over the samples between each sample and the local optimum reached by
    warm-starting SCvx from it, per variable over the K nodes (the paper's Table 4).

    conditional_seed None: the paper's protocol (unconditional samples, the problem each sample
    poses, widest bounds). Otherwise: samples conditioned on held-out problems 0..n-1 of that
    seed, each warm-starting its own problem (this project's use). `project` > 0: each sample
    is first projected onto the dynamics of its problem (TrajDiffuser.project), and the MSE is
    that of the projected sample. `vehicle` (paper protocol only): the samples are conditioned
    on the widest-bound vehicle the optimizer then uses, not drawn unconditionally; their
    initial states are drawn as in the paper (TrajDiffuser.sample(..., boundary=False)).

    `data` (paper protocol only; `model` None): the optimizer's own solutions of problems 0..n-1
    of root seed `seed` (the paper's distribution), solved as `generate` solves a dataset's
    records, take the samples' place; the result's "data" says how each problem was solved. That
    is the expected score of a model that draws the data exactly (an estimate with sampling error
    at this n), since the widest-bound optimum flies another vehicle than the one the data drew
    (docs/journal.md, session 28).

    `sampler`: the sampler of the conditioned samples (conditional protocol). In the paper's
    protocols a sampler other than DDIM draws in two stages: the DDIM sample poses the problem
    (its node-0 state), and the trajectory is then drawn by `sampler` for that problem, as
    `land` would draw it; the MSE is that trajectory's. `guidance_below`: the DDIM's guidance
    limit on conditioned draws (None: sampling_plan.GUIDANCE_BELOW)."""
    from ..diffusion.model import check_sample_count

    check_sample_count(n)  # samples, or the data's problems: bounded as a draw is
    if (vehicle or data) and (conditional_seed is not None or project):
        raise UserError("the paper-vehicle and paper-data protocols are variants of the paper protocol: "
                        "no held-out problems, no projection")
    if data and (model is not None or vehicle or sampler != "ddim" or steps is not None
                 or guidance_below is not None):
        raise UserError("the paper-data protocol draws no samples: no model, vehicle, sampler, steps or "
                        "guidance limit applies")
    per_var: dict[str, list[float]] = {k: [] for k in PAPER_ROWS}
    thrust_time: list[dict[str, float]] = []  # per converged case: _thrust_and_time's inputs
    statuses: dict[str, int] = {}  # of the warm-started re-solves, one per case
    first = None  # the first SampleResult, for the plan it ran
    data_statuses: dict[str, int] | None = None  # data: how each problem of the seed was solved
    if data:
        cases, data_statuses = _data_cases(n, seed)
    elif conditional_seed is None:
        sample = model.sample(widest_bound_vehicle() if vehicle else None, n=n, steps=steps, seed=seed,
                              boundary=not vehicle, guidance_below=guidance_below)
        first = sample
        cases = [(None, z, t) for z, t in zip(sample.z, sample.t_f)]
        if sampler != "ddim":
            cases = _redrawn(model, cases, sampler, steps, seed, guidance_below)
    else:
        cases = []
        for i in range(n):
            problem = sample_problem(conditional_seed, i)
            if problem.infeasibility_reason() is None:
                s = model.sample(problem, n=1, steps=steps, seed=seed + i, sampler=sampler,
                                 guidance_below=guidance_below)
                first = first or s
                cases.append((problem, s.z[0], s.t_f[0]))
    for problem, z, t_f in cases:
        if not (np.all(np.isfinite(z)) and math.isfinite(t_f) and t_f > 0 and z[13, 0] > WIDEST_BOUNDS["m_dry"]):
            statuses["invalid_sample"] = statuses.get("invalid_sample", 0) + 1
            continue
        try:
            target = problem or problem_from_sample(z)
        except Exception:  # a sample whose initial state is not a valid problem
            statuses["invalid_problem"] = statuses.get("invalid_problem", 0) + 1
            continue
        if project:
            z, t_f = model.project_one(target, z, t_f, project)
        result = solve(target, warm_start=Trajectory(z, float(t_f)))
        statuses[result.status] = statuses.get(result.status, 0) + 1
        if not result.converged:
            continue
        err = (z - result.trajectory.z) ** 2
        for name, row in PAPER_ROWS.items():
            per_var[name].append(float(err[row].mean()))
        norm_s, norm_o = np.linalg.norm(z[CONTROL], axis=0), np.linalg.norm(result.trajectory.z[CONTROL], axis=0)
        thrust_time.append({"norm_sample": float(norm_s.mean()), "norm_optimum": float(norm_o.mean()),
                            "norm_mse": float(((norm_s - norm_o) ** 2).mean()),
                            "t_f_sample": float(t_f), "t_f_optimum": float(result.t_f)})
    table = {name: {"mse": float(np.mean(v)) if v else None, "std": float(np.std(v)) if v else None,
                    "paper_mse": PAPER_MSE[name],
                    "below_paper": bool(v and np.mean(v) < PAPER_MSE[name])} for name, v in per_var.items()}
    n_used = len(per_var["M"])
    protocol = (f"conditional on held-out seed {conditional_seed}" if conditional_seed is not None
                else "paper (conditioned on the widest-bound vehicle, initial states drawn)" if vehicle
                else f"paper, the data itself (the optimizer's solutions of seed {seed} as the samples)" if data
                else "paper (unconditional, widest bounds)")
    if sampler != "ddim" and conditional_seed is None and not data:
        protocol += f"; trajectories redrawn by the {sampler} sampler for the problem each DDIM sample poses"
    return {"protocol": protocol, "sampler": None if data else sampler,
            # the plan of the first draw: in the paper protocols the DDIM draw whose samples pose
            # the problems (redrawn by `sampler` where it is another)
            "sample_plan": None if first is None else {"sampler": first.sampler, "steps": first.steps,
                                                "spacing": first.spacing, "guidance": first.guidance,
                                                "guidance_below": first.guidance_below},
            "n_samples": len(cases), "n_converged": n_used, "statuses": statuses, "table": table,
            # data: the seed's problems, solved as `generate` solves them; the converged ones are the samples
            "data": None if data_statuses is None else {"root_seed": seed, "n_problems": n,
                                                        "statuses": data_statuses},
            "project_iterations": project,
            "thrust_and_time": _thrust_and_time(thrust_time),
            "all_below_paper": bool(n_used and all(r["below_paper"] for r in table.values()))}


def _data_cases(n: int, seed: int) -> tuple[list, dict[str, int]]:
    """(None, z, t_f) of the optimizer's solution of each of problems 0..n-1 of root seed `seed`
    that converges, solved as `generate` solves a dataset's records (its distribution, settings
    and time limit: dataset.generate.config_tasks), and the statuses of all n."""
    from ..dataset.generate import GenerateConfig, config_tasks
    from ..dataset.records import STATUS_NAMES, solve_task

    cases, statuses = [], {}
    for task in config_tasks(GenerateConfig(n=n, seed=seed, out=""), range(n)):
        record = solve_task(task)
        status = STATUS_NAMES[int(record["status"])]
        statuses[status] = statuses.get(status, 0) + 1
        if status == "converged":
            cases.append((None, np.asarray(record["z"]), float(record["t_f"])))
    return cases, statuses


def _thrust_and_time(cases: list[dict[str, float]]) -> dict[str, Any] | None:
    """Where the thrust rows' MSE comes from: the samples' mean thrust magnitude and t_f beside
    their optima's (None without a converged case). In the paper protocols the optimum is posed
    with the widest bounds (WIDEST_BOUNDS: a minimum-time landing near full thrust) while an
    unconditional sample flies the vehicle it drew, anywhere in the distribution's T_max range;
    conditioned on the widest-bound vehicle (paper-vehicle) the draws still fall short of its
    thrust, a corner of the data the model has hardly seen (docs/journal.md, session 26)."""
    if not cases:
        return None

    def mean(key: str) -> float:
        return float(np.mean([c[key] for c in cases]))

    return {"thrust_norm_sample_mean": mean("norm_sample"), "thrust_norm_optimum_mean": mean("norm_optimum"),
            "thrust_norm_mse": mean("norm_mse"), "t_f_sample_mean": mean("t_f_sample"),
            "t_f_optimum_mean": mean("t_f_optimum"),
            "t_f_ratio_median": float(np.median([c["t_f_sample"] / c["t_f_optimum"] for c in cases]))}


def _redrawn(model, cases: list, sampler: str, steps: int | None, seed: int, guidance_below: int | None = None) -> list:
    """For each (None, z, t_f) of the paper's protocol: (the problem z poses, a trajectory drawn
    for it by `sampler`). Samples that pose no valid problem are kept as they are, to be
    counted invalid by the caller."""
    out = []
    for i, (_, z, t_f) in enumerate(cases):
        try:
            problem = problem_from_sample(z)
        except Exception:  # counted by the caller, which poses it again
            out.append((None, z, t_f))
            continue
        s = model.sample(problem, n=1, steps=steps, seed=seed + i, sampler=sampler, guidance_below=guidance_below)
        out.append((problem, s.z[0], s.t_f[0]))
    return out


def runtime(model, counts: tuple[int, ...] = (1, 10, 50, 100), seed: int = 0, steps: int | None = None,
            workers: int = 2, include_ddpm: bool = False) -> dict[str, Any]:
    """Wall time to produce 1, 10, 50, 100 trajectories: diffusion sampling (batched) vs the
    optimizer, sequential cold solves and the dataset process pool (the paper's Figure 10)."""
    from ..dataset import GenerateConfig, generate

    problems = [sample_problem(seed, i) for i in range(max(counts))]
    solve(problems[0])  # one-time compile, not counted
    model.sample(None, n=2, steps=steps)
    rows = []
    for n in counts:
        row: dict[str, Any] = {"n": n}
        row["diffusion_ddim_s"] = model.sample(None, n=n, steps=steps, seed=seed).wall_s
        if include_ddpm:
            row["diffusion_ddpm_s"] = model.sample(None, n=n, sampler="ddpm", seed=seed).wall_s
        t0 = time.perf_counter()
        conv = sum(solve(p).converged for p in problems[:n])
        row["optimizer_sequential_s"] = time.perf_counter() - t0
        row["optimizer_sequential_converged"] = conv
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            summary = generate(GenerateConfig(n=n, seed=seed, out=Path(tmp) / "d", workers=workers))
            row["optimizer_pool_s"] = time.perf_counter() - t0
            row["optimizer_pool_converged"] = summary.counts.get("converged", 0)
        row["paper_diffusion_s"] = PAPER_RUNTIME_S["diffusion"].get(n)
        row["paper_optimizer_s"] = PAPER_RUNTIME_S["optimizer"].get(n)
        rows.append(row)
    return {"seed": seed, "workers": workers, "rows": rows}


def plot_runtime(report: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure

    rows = report["rows"]
    n = [r["n"] for r in rows]
    fig = Figure(figsize=(7, 4.5), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    series = [("diffusion_ddim_s", "TrajDiffuser (DDIM)", "tab:blue", "-"),
              ("diffusion_ddpm_s", "TrajDiffuser (DDPM 1000)", "tab:cyan", "-"),
              ("optimizer_sequential_s", "SCvx, sequential", "tab:red", "-"),
              ("optimizer_pool_s", f"SCvx, {report['workers']}-process pool", "tab:orange", "-"),
              ("paper_diffusion_s", "paper: diffusion", "tab:blue", "--"),
              ("paper_optimizer_s", "paper: optimizer", "tab:red", "--")]
    for key, label, color, ls in series:
        if key in rows[0] and rows[0][key] is not None:
            ax.plot(n, [r[key] for r in rows], marker="o", color=color, ls=ls, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("trajectories")
    ax.set_ylabel("wall time [s]")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(path, format="png")
    return path
