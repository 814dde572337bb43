"""Benchmarks that a user can rerun: `trajdiffuser bench solve --n 50 --seed 0 [--json]`."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import subprocess
import sys
import time
from datetime import datetime, timezone

import numpy as np

from . import __version__
from .errors import UserError
from .optimizer import Settings, solve
from .problem import Problem, StcAoa, sample_problem
from .threads import resolve_threads

TW_TARGET = 1.05  # the convergence-rate target is over problems with T/W >= this


def machine_info() -> dict:
    return {"machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}


def _stats(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p90": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}


def bench_solve(n: int = 50, seed: int = 0, solver: str = "clarabel", progress=None) -> dict:
    """Cold-start SCvx over problems 0..n-1 of `seed`: convergence, iterations, wall time, split.

    The first solve of a process also builds the subproblem (and, for the CVXPY solvers,
    compiles the CVXPY model); that one-time cost is
    measured separately (`compile_s`) and not counted in the per-solve times.
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    settings = Settings(solver=solver)
    t0 = time.perf_counter()
    solve(_warmup_problem(), settings=settings)
    compile_s = time.perf_counter() - t0

    rows = []
    for i in range(n):
        problem = sample_problem(seed, i)
        r = solve(problem, settings=settings)
        rows.append({"index": i, "tw": problem.thrust_to_weight, "status": r.status, "iterations": r.iterations,
                     "wall_s": r.wall_s, "t_f": r.t_f, "split": (r.time_discretize_s, r.time_solve_s,
                                                                 r.time_check_s, r.time_other_s)})
        if progress is not None:
            progress(i + 1, n, r)
    return summarize(rows, n=n, seed=seed, solver=solver, compile_s=compile_s)


def summarize(rows: list[dict], **meta) -> dict:
    feasible = [r for r in rows if r["tw"] >= 1.0]
    target = [r for r in rows if r["tw"] >= TW_TARGET]
    conv = [r for r in rows if r["status"] == "converged"]
    infeasible = [r for r in rows if r["status"] == "infeasible"]
    split = np.array([r["split"] for r in conv]) if conv else np.zeros((0, 4))
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        **meta,
        "n_problems": len(rows),
        "statuses": statuses,
        "n_tw_ge_1": len(feasible),
        "converged_rate_tw_ge_1": _rate(feasible),
        "n_tw_ge_1_05": len(target),
        "converged_rate_tw_ge_1_05": _rate(target),
        # problems answered `infeasible` before any solve (feasibility.py: proofs, not guesses)
        "n_tw_ge_1_05_proven_infeasible": sum(r["status"] == "infeasible" for r in target),
        "converged_rate_tw_ge_1_05_excluding_proven_infeasible": _rate([r for r in target if r["status"] != "infeasible"]),
        "iterations_converged": _stats([r["iterations"] for r in conv]),
        "wall_s_converged": _stats([r["wall_s"] for r in conv]),
        "time_split_median_s": dict(zip(("discretize", "solve", "check", "other"),
                                        (float(v) for v in np.median(split, axis=0)))) if conv else None,
        "infeasible_wall_s_max": max((r["wall_s"] for r in infeasible), default=None),
        "failures": [{"index": r["index"], "tw": round(r["tw"], 3), "status": r["status"]}
                     for r in rows if r["status"] not in ("converged", "infeasible")],
        "machine": machine_info(),
        "version": __version__,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def _rate(rows: list[dict]) -> float | None:
    return sum(r["status"] == "converged" for r in rows) / len(rows) if rows else None


def _warmup_problem() -> Problem:
    return Problem(r0=(2.0, 0.5, -0.5), v0=(-0.7, -0.3, -0.3), q0=(1.0, 0.0, 0.0, 0.0), omega0=(0.0, 0.0, 0.0),
                   m_wet=3.0, m_dry=1.0, T_min=0.3, T_max=6.0, delta_max_deg=30.0)


def bench_solvers(n: int = 10, seed: int = 0,
                  solvers: tuple[str, ...] = ("clarabel", "clarabel-cvxpy", "ecos", "qoco")) -> dict:
    """The same cold-start problems solved with each conic solver: t_f agreement and time."""
    per_solver: dict[str, list] = {s: [] for s in solvers}
    for s in solvers:
        solve(_warmup_problem(), settings=Settings(solver=s))
    for i in range(n):
        problem = sample_problem(seed, i)
        if problem.infeasibility_reason() is not None:
            continue
        for s in solvers:
            r = solve(problem, settings=Settings(solver=s))
            per_solver[s].append((i, r.status, r.t_f, r.iterations, r.wall_s))
    ref = solvers[0]
    gaps = {}
    for s in solvers[1:]:
        pairs = [(a[0], abs(a[2] - b[2])) for a, b in zip(per_solver[ref], per_solver[s])
                 if a[1] == "converged" and b[1] == "converged"]
        gaps[f"{s}_vs_{ref}"] = {"n_both_converged": len(pairs),
                                 "max_abs_dt_f": max((d for _, d in pairs), default=None),
                                 "n_within_1e-4": sum(d <= 1e-4 for _, d in pairs),  # the optimizer issue's target
                                 "abs_dt_f_by_index": {str(i): d for i, d in pairs}}
    return {
        "n": n, "seed": seed, "t_f_gaps": gaps,
        "solvers": {s: {"converged": sum(r[1] == "converged" for r in rows),
                        "n": len(rows),
                        "iterations_median": _stats([r[3] for r in rows if r[1] == "converged"])["median"],
                        "wall_s_median": _stats([r[4] for r in rows if r[1] == "converged"])["median"],
                        "rows": [dict(zip(("index", "status", "t_f", "iterations", "wall_s"), r)) for r in rows]}
                    for s, rows in per_solver.items()},
        "machine": machine_info(), "version": __version__,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def bench_generate(n: int = 200, seed: int = 0, solver: str = "clarabel", workers: tuple[int, ...] = (1, 2),
                   progress_factory=None, warm_start: str | None = None) -> dict:
    """Converged trajectories per second of `generate` with 1 and 2 local workers; with
    `warm_start` (a model directory, "" = the shipped model) also of the generation whose
    initial guesses TrajDiffuser draws, under "warm_start".

    Each run writes a fresh temporary store and is timed end to end: worker start-up (spawn,
    imports, first subproblem build), solving, and writing the store; a warm run also loads
    the model in the writing process.
    """
    report = {"n": n, "seed": seed, "solver": solver, "version": __version__, "machine": machine_info(),
              "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    report.update(_generation_rates(n, seed, solver, workers, progress_factory, None))
    if warm_start is not None:
        report["warm_start"] = {"model": warm_start or "shipped",
                                **_generation_rates(n, seed, solver, workers, progress_factory, warm_start)}
    return report


def _generation_rates(n: int, seed: int, solver: str, workers: tuple[int, ...], progress_factory,
                      warm_start: str | None) -> dict:
    import tempfile
    from pathlib import Path

    from .dataset import GenerateConfig, generate

    runs = {}
    label = "warm-started, " if warm_start is not None else ""
    with tempfile.TemporaryDirectory(prefix="trajdiffuser-bench-") as tmp:
        for w in workers:
            config = GenerateConfig(n=n, seed=seed, out=Path(tmp) / f"w{w}", workers=w, solver=solver)
            progress = progress_factory(f"{label}{w} worker(s)") if progress_factory else None
            guesses = None
            if warm_start is not None:  # each run loads the model afresh, as `generate --warm-start` does
                from .warm_starts import WarmStarts

                guesses = WarmStarts(warm_start)
            if progress is not None:
                with progress:
                    summary = generate(config, progress, guesses=guesses)
            else:
                summary = generate(config, guesses=guesses)
            runs[w] = summary
    out: dict = {}
    for w, s in runs.items():
        key = "rate_1_worker" if w == 1 else f"rate_{w}_workers"
        out[key] = s.rate_converged
        out[f"run_{w}"] = {"wall_s": s.wall_s, "converged": s.counts.get("converged", 0),
                           "counts": {k: v for k, v in s.counts.items() if v}}
        if warm_start is not None:
            out[f"run_{w}"]["converged_by_start"] = s.starts
    if 1 in runs and 2 in runs and out["rate_1_worker"] > 0:
        out["speedup_2_vs_1"] = out["rate_2_workers"] / out["rate_1_worker"]
    return out


def bench_warmstart(n: int = 50, seed: int = 2, model=None, samples: int | None = None, progress=None,
                    stc_aoa: bool = False, compose: dict | None = None) -> dict:
    """Cold SCvx vs `land` (TrajDiffuser warm start, sampling included) on problems 0..n-1 of
    `seed`, which must not be the seed the model was trained on. `stc_aoa`: every problem carries
    the angle-of-attack STC (V_alpha 2, 10 deg); `compose`: a composition spec, with which each
    problem is also landed (`land --compose`, the "composed" column)."""
    from .diffusion import TrajDiffuser
    from .guidance import LandSettings, land

    model = model or TrajDiffuser.load()
    trained_seed = (model.meta.get("dataset") or {}).get("root_seed")
    if trained_seed is not None and int(trained_seed) == int(seed):
        raise UserError(f"--seed {seed} is the seed the model was trained on; choose a disjoint seed "
                        f"for held-out problems")
    settings = Settings()
    how = LandSettings() if samples is None else LandSettings(samples=samples)  # None: land's default
    solve(_warmup_problem(), settings=settings)
    land(_warmup_problem(), model, how)
    composed_how = dataclasses.replace(how, compose=compose) if compose is not None else None
    columns = ("cold", "warm") + (("composed",) if compose is not None else ())
    rows = []
    for i in range(n):
        problem = sample_problem(seed, i)
        if stc_aoa:
            problem = problem.replace(stc_aoa=StcAoa())
        cold = solve(problem, settings=settings)
        row = {"index": i, "tw": problem.thrust_to_weight, "cold": _run_row(cold, cold.wall_s, cold.iterations)}
        for key, landing in (("warm", how), ("composed", composed_how)):
            if landing is not None:
                warm = land(problem, model, landing)
                row[key] = _run_row(warm.result, warm.wall_s, warm.summary()["iterations_total"],
                                    fallback=warm.fallback, sample_s=warm.sample_s)
        rows.append(row)
        if progress is not None:
            progress(i + 1, n)
    how = how.resolved(model)
    report = {"n": n, "seed": seed, "samples": how.samples, "sampler": how.sampler, "steps": how.steps,
              "trained_on_seed": trained_seed, "version": __version__,
              "machine": machine_info(), "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "stc_aoa": stc_aoa, **{key: _warm_summary(rows, key) for key in columns}}
    if compose is not None:
        from .compose import describe

        report["compose"] = describe(compose)
        c, k = report["cold"]["iterations_median"], report["composed"]["iterations_median"]
        report["composed_vs_cold_iterations"] = k / c if c and k is not None else None
    both = [r for r in rows if r["cold"]["converged"] and r["warm"]["converged"]]
    if both:
        rel = np.array([(r["warm"]["t_f"] - r["cold"]["t_f"]) / r["cold"]["t_f"] for r in both])
        report["t_f_warm_vs_cold"] = {"median_relative": float(np.median(rel)), "mean_relative": float(rel.mean()),
                                      "fraction_warm_lower": float(np.mean(rel < -1e-6)), "n": len(both)}
    c, w = report["cold"], report["warm"]
    if c["iterations_median"] and w["iterations_median"] is not None:
        report["ratios"] = {"iterations": w["iterations_median"] / c["iterations_median"],
                            "wall": w["wall_median_s"] / c["wall_median_s"]}
        if both:  # per problem, cold and warm in the same minute: steadier on a machine whose speed drifts
            report["ratios"]["wall_paired_median"] = float(np.median([r["warm"]["wall_s"] / r["cold"]["wall_s"]
                                                                      for r in both]))
    report["rows"] = rows
    return report


def _run_row(result, wall_s: float, iterations: int, **extra) -> dict:
    return {"status": result.status, "converged": result.converged, "iterations": iterations, "wall_s": wall_s,
            "t_f": float(result.t_f) if result.converged else None, **extra}


def _warm_summary(rows: list[dict], key: str) -> dict:
    feasible = [r[key] for r in rows if r["tw"] >= 1.0]
    conv = [r for r in feasible if r["converged"]]
    out = {"n_tw_ge_1": len(feasible), "converged": len(conv),
           "converged_rate": len(conv) / len(feasible) if feasible else None,
           "iterations_median": float(np.median([r["iterations"] for r in conv])) if conv else None,
           "wall_median_s": float(np.median([r["wall_s"] for r in conv])) if conv else None,
           "wall_p90_s": float(np.percentile([r["wall_s"] for r in conv], 90)) if conv else None}
    if key != "cold":
        out["fallbacks"] = sum(r["fallback"] for r in feasible)
        out["sample_median_s"] = float(np.median([r["sample_s"] for r in feasible])) if feasible else None
    return out


def bench_sample(model=None, repeats: int = 9, ddpm: bool = True, seed: int = 0,
                 guidance_below: int | None = None) -> dict:
    """Sampling wall time of conditioned samples: 1 and 100 with the model's default DDIM
    (sampling_plan.DDIM_STEPS steps, DDIM_SPACING, GUIDANCE), 100 with DDPM (1000 steps); the
    median of `repeats` runs (DDPM: one run), after a warm-up of each batch size. The first few
    calls of a process are slower (allocator, kernels, caches); `ddim_n1_first_s` is the first
    default call after a one-step warm-up, as `land` makes it. With a distilled sampler
    (MODEL_DIR/distilled) also 1, 16 and 100 of its one-pass samples. `guidance_below`: the
    DDIM's guidance limit (None: the default, sampling_plan.GUIDANCE_BELOW)."""
    from .diffusion import TrajDiffuser
    from .sampling_plan import resolve_plan

    model = model or TrajDiffuser.load()
    problem = _warmup_problem()
    plan = resolve_plan(model, "ddim", guidance_below=guidance_below)
    model.sample(problem, n=1, steps=1)
    first = model.sample(problem, n=1, seed=seed, guidance_below=guidance_below).wall_s
    for n, warm_up_steps in ((1, 40), (100, 2)):
        model.sample(problem, n=n, steps=warm_up_steps)
    out = {"model": {"arch": model.config.arch, "dims": list(model.config.dims),
                     "parameters": model.net.n_parameters()},
           "torch_threads": __import__("torch").get_num_threads(), "machine": machine_info(),
           "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "version": __version__,
           "ddim": {"steps": plan.steps, "spacing": plan.spacing, "guidance": plan.guidance,
                    "guidance_below": plan.guidance_below}}
    for n in (1, 100):
        times = [model.sample(problem, n=n, seed=seed + r, guidance_below=guidance_below).wall_s
                 for r in range(repeats)]
        out[f"ddim_n{n}_s"] = float(np.median(times))
    out["ddim_n1_first_s"] = first
    if model.student is not None:  # the one-step sampler land uses: 16 warm starts, and the same sizes
        for n in (1, 16, 100):
            model.sample(problem, n=n, sampler="distilled")
            times = [model.sample(problem, n=n, sampler="distilled", seed=seed + r).wall_s for r in range(repeats)]
            out[f"distilled_n{n}_s"] = float(np.median(times))
    if ddpm:
        ddpm = model.sample(problem, n=100, sampler="ddpm", seed=seed, guidance_below=guidance_below)
        out["ddpm1000_n100_s"], out["ddpm_guidance_below"] = ddpm.wall_s, ddpm.guidance_below
    return out


# ---------------------------------------------------------------------------------------
# under load: the same work with other processes owning the cores
# ---------------------------------------------------------------------------------------

LOAD_RATIO_TARGET = 4.0  # issue "Hardening": loaded time <= 4x idle


@contextlib.contextmanager
def busy_loops(count: int):
    """`count` processes that spin on a core each (what `generate --workers 2` or a second
    job does to a shared machine), stopped however the block ends."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        time.sleep(0.5 if procs else 0.0)  # let them reach their cores
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def bench_load(seed: int = 20261216, busy: int = 2, landings: int = 8, progress=None) -> dict:
    """Idle against loaded (`busy` spinning processes beside it): `land` in-process on
    `landings` feasible problems of `seed` (the slowest loaded landing against the idle
    median), and as whole processes with the user's defaults `solve`, `sample --n 100`,
    `generate --n 40` and `train --steps 30` (on the store that `generate` wrote)."""
    import tempfile
    from pathlib import Path

    from .diffusion import TrajDiffuser
    from .guidance import LandSettings, land

    problems = [p for p in (sample_problem(seed, i) for i in range(4 * landings))
                if p.infeasibility_reason() is None][:landings]
    model = TrajDiffuser.load()
    land(problems[0], model, LandSettings())  # start-up (model warm-up, kernels) is not timed
    phases: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="trajdiffuser-load-") as tmp:
        tmp_path = Path(tmp)
        problem_file = tmp_path / "problem.json"
        problem_file.write_text(problems[0].to_json())
        for phase, count in (("idle", 0), ("loaded", busy)):
            with busy_loops(count):
                times = []
                for p in problems:
                    times.append(land(p, model, LandSettings()).wall_s)
                out = {"land_s": times}
                commands = {
                    "solve": ["solve", str(problem_file)],
                    "sample": ["sample", "--problem", str(problem_file), "--n", "100",
                               "--out", str(tmp_path / f"samples-{phase}.npz")],
                    "generate": ["generate", "--n", "40", "--seed", str(seed),
                                 "--out", str(tmp_path / f"data-{phase}")],
                    "train": ["train", "--data", str(tmp_path / "data-idle"), "--out", str(tmp_path / f"model-{phase}"),
                              "--steps", "30", "--batch", "16"],
                }
                for name, argv in commands.items():
                    out[f"{name}_s"] = _process_wall(argv)
                phases[phase] = out
            if progress is not None:
                progress(phase)
    idle, loaded = phases["idle"], phases["loaded"]
    idle_median = float(np.median(idle["land_s"]))
    ratios = {"land_slowest_vs_idle_median": max(loaded["land_s"]) / idle_median}
    for name in ("solve", "sample", "generate", "train"):
        ratios[name] = loaded[f"{name}_s"] / idle[f"{name}_s"]
    return {"seed": seed, "busy_processes": busy, "landings": len(problems), "version": __version__,
            "machine": machine_info(), "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "threads": resolve_threads(), "idle": idle, "loaded": loaded,
            "land_idle_median_s": idle_median, "land_loaded_max_s": max(loaded["land_s"]),
            "ratios": ratios, "target_ratio": LOAD_RATIO_TARGET,
            "all_met": all(r <= LOAD_RATIO_TARGET for r in ratios.values())}


def _process_wall(argv: list[str]) -> float:
    """Wall time of `trajdiffuser ARGV` as a user runs it (a new process, default settings)."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "trajdiffuser", *argv], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode not in (0, 1):  # 1: a solve that did not converge is still a measurement
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1][:200]
        raise UserError(f"bench: `trajdiffuser {argv[0]}` exited {done.returncode}: {tail}")
    return wall


STARTUP_TARGETS_S = {"solve": 1.2, "land": 3.5}  # whole processes, idle machine (issue "Hardening")


def bench_startup(seed: int = 20261216, repeats: int = 5) -> dict:
    """`trajdiffuser solve P.json` and `trajdiffuser land P.json` as whole processes, the way a
    user runs them (start-up, imports, the work, the output files): wall times of `repeats`
    runs each on the first feasible problem of `seed`, interleaved."""
    import tempfile
    from pathlib import Path

    problem = next(p for p in (sample_problem(seed, i) for i in range(100)) if p.infeasibility_reason() is None)
    from .optimizer.discretize import kernels

    times: dict[str, list[float]] = {"solve": [], "land": []}
    with tempfile.TemporaryDirectory(prefix="trajdiffuser-startup-") as tmp:
        path = Path(tmp) / "problem.json"
        path.write_text(problem.to_json())
        for i in range(repeats):  # each landing into a new folder, as a user's first run writes
            times["solve"].append(_process_wall(["solve", str(path)]))
            times["land"].append(_process_wall(["land", str(path), "--out", str(Path(tmp) / f"land{i}")]))
    out = {"seed": seed, "repeats": repeats, "version": __version__, "machine": machine_info(),
           "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "kernels": "ahead-of-time" if kernels.__name__.endswith("_kernels_aot") else "numba JIT"}
    for name, values in times.items():
        out[name] = {"median_s": float(np.median(values)), "max_s": max(values), "runs_s": values,
                     "target_s": STARTUP_TARGETS_S[name], "met": float(np.median(values)) <= STARTUP_TARGETS_S[name]}
    return out


def bench_compose(n: int = 50, seed: int = 20261222, model=None) -> dict:
    """Composition at the settings a user gets: `sample --compose product:stc_aoa` and
    `negation:stc_aoa` by reverse DDIM (`--sampler reverse`: the product and negation rows) and
    by annealed MALA (`--sampler mala`: the *_mcmc rows), each at its default steps;
    `default_sampler` says which row is what `sample --compose` draws without --sampler. The
    percentage of the nodes of n unconditional samples that violate the angle-of-attack STC
    (V_alpha 2, 10 deg) and their dynamics violation beside the model's own samples'
    (evaluate/compose.stc_experiment; `report` runs the same with the paper's budget)."""
    from .compose import SamplerSettings
    from .diffusion import TrajDiffuser
    from .evaluate.compose import stc_experiment, stc_specs
    from .sampling_plan import composed_request

    model = model or TrajDiffuser.load()
    result = stc_experiment(model, n=n, seed=seed, reverse=SamplerSettings("reverse"), mcmc=SamplerSettings("mala"))
    result.pop("_samples")
    result["sets"] = result.pop("rows")  # the report printer leaves out per-problem "rows"
    defaults = {op: composed_request(None, compose=spec).sampler for op, spec in stc_specs().items()}
    return {**result, "default_sampler": defaults, "version": __version__, "machine": machine_info(),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def bench_mission(n: int = 30, seed: int = 20261217, glideslope_deg: float | None = 10.0,
                  tilt_max_deg: float | None = 75.0, omega_max_deg: float | None = 90.0, model=None,
                  progress=None) -> dict:
    """The mission constraints on problems 0..n-1 of `seed` (the paper's distribution plus
    the constraints): for each problem not proven infeasible, a cold solve of the paper's
    problem, a cold solve with the constraints and `land` with them (TrajDiffuser's warm
    start, drawn by a model that never saw them). Reports convergence, the growth of t_f, warm
    vs cold iterations, how often each constraint binds (within 1e-6 at some node) and the
    largest violation the independent check found on a converged solution."""
    from .diffusion import TrajDiffuser
    from .guidance import LandSettings, land
    from .optimizer.socp import mission_values

    model = model or TrajDiffuser.load()
    settings = Settings()
    limits = {"glideslope_deg": glideslope_deg, "tilt_max_deg": tilt_max_deg, "omega_max_deg": omega_max_deg}
    solve(_warmup_problem().replace(**limits), settings=settings)
    land(_warmup_problem().replace(**limits), model, LandSettings())
    rows, skipped = [], {}
    for i in range(n):
        plain = sample_problem(seed, i)
        mission = plain.replace(**limits)
        reason = mission.infeasibility_reason()
        if reason is not None:
            key = "initial state outside a mission constraint" if "initial" in reason else "paper's proofs"
            skipped[key] = skipped.get(key, 0) + 1
            continue
        base, cold = solve(plain, settings=settings), solve(mission, settings=settings)
        warm = land(mission, model, LandSettings())
        row = {"index": i, "plain": _run_row(base, base.wall_s, base.iterations),
               "cold": _run_row(cold, cold.wall_s, cold.iterations),
               "warm": _run_row(warm.result, warm.wall_s, warm.summary()["iterations_total"], fallback=warm.fallback)}
        if cold.converged:
            g = mission_values(cold.trajectory.x, mission)
            g["glideslope"] = g.get("glideslope", np.zeros(1))[:-1]  # the last node, r = 0, is the apex: always on it
            row["binding"] = [name for name, values in g.items() if values.size and values.max() > -1e-6]
            row["max_violation"] = max([cold.check.max_constraint_violation] +
                                       ([warm.result.check.max_constraint_violation] if warm.converged else []))
        rows.append(row)
        if progress is not None:
            progress(i + 1, n)
    solved = [r for r in rows if r["cold"]["converged"]]
    both = [r for r in solved if r["plain"]["converged"]]
    growth = [r["cold"]["t_f"] / r["plain"]["t_f"] - 1.0 for r in both]
    paired = [r for r in solved if r["warm"]["converged"]]
    out = {"n": n, "seed": seed, **limits, "version": __version__, "machine": machine_info(),
           "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "skipped_proven_infeasible": skipped, "problems": len(rows),
           "converged": {k: sum(r[k]["converged"] for r in rows) for k in ("plain", "cold", "warm")},
           "warm_fallbacks": sum(r["warm"]["fallback"] for r in rows),
           "t_f_growth": {"median": float(np.median(growth)) if growth else None,
                          "max": float(max(growth)) if growth else None, "n": len(growth)},
           "iterations_median": {k: float(np.median([r[k]["iterations"] for r in rows if r[k]["converged"]]))
                                 if any(r[k]["converged"] for r in rows) else None for k in ("plain", "cold", "warm")},
           "warm_vs_cold_iterations_paired_median": float(np.median(
               [r["warm"]["iterations"] / r["cold"]["iterations"] for r in paired])) if paired else None,
           "t_f_warm_minus_cold_max_abs": max((abs(r["warm"]["t_f"] - r["cold"]["t_f"]) for r in paired), default=None),
           "binding": {name: sum(name in r.get("binding", []) for r in solved)
                       for name in ("glideslope", "tilt", "omega_max")},
           "max_violation_converged": max((r["max_violation"] for r in solved), default=None),
           "rows": rows}
    return out
