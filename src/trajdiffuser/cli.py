"""The `trajdiffuser` command line: parses arguments, calls the library, prints.

Every subcommand is a thin wrapper around a library function (Problem.load, optimizer.solve,
demo.run_demo, bench.bench_solve ...). This is the only module that prints or exits.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import __version__
from .errors import UserError
from .jsonio import dumps as _dumps
from .sampling_plan import (CHAIN_STEPS, COMPOSED_SAMPLER, DDIM_SPACING, DDIM_STEPS, DDIM_STEPS_UNGUIDED, GUIDANCE,
                            GUIDANCE_BELOW, LAND_COMPOSED_STEPS, LAND_STEPS, LEAPFROG, MCMC_LEVELS, MCMC_STEPS,
                            MODEL_SAMPLER_NAMES, NEGATION_SAMPLER, REVERSE_STEPS, SAMPLER_NAMES, STEP_SCALE,
                            STEP_SCALES, STEP_SIZE)

PROG = "trajdiffuser"
EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USER_ERROR = 0, 1, 2
SOLVER_CHOICES = ("clarabel", "clarabel-cvxpy", "ecos", "qoco")  # = optimizer.scvx.SOLVERS (tested); cvxpy loads lazily

EXIT_CODES_EPILOG = """\
exit codes:
  0  success (for solve and demo: the solve converged and passed the nonlinear check)
  1  the solve ran but did not converge (status infeasible, max_iterations, solver_error or time_limit)
  2  user error: bad arguments, unreadable or invalid problem / guess file, unwritable output,
     a dataset path that is not a store of this tool, is corrupt, or was made with other arguments
 130 interrupted (Ctrl-C or SIGTERM); generate, train and distill commit what finished first; rerun to resume
"""


# ---------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with `argv` (default: sys.argv[1:]); returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) and argparse's own usage errors (2)
        return int(exc.code or 0)
    try:
        from .threads import limit_process

        limit_process(args.threads)  # first: before torch or scipy's BLAS start their pools
        return args.func(args)
    except UserError as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(_os_message(exc))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return EXIT_USER_ERROR


def _os_message(exc: OSError) -> str:
    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc)


class _OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (the command and what is wrong, no usage
    block): `--help` shows the usage."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{PROG}: error: {message[:300]} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = _OneLineParser(
        prog=PROG, formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
        description="6-DoF minimum-time powered-descent trajectories by successive convexification (SCvx).")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_problem(sub, fmt)
    _add_solve(sub, fmt)
    _add_land(sub, fmt)
    _add_demo(sub, fmt)
    _add_generate(sub, fmt)
    _add_data(sub, fmt)
    _add_train(sub, fmt)
    _add_distill(sub, fmt)
    _add_sample(sub, fmt)
    _add_evaluate(sub, fmt)
    _add_report(sub, fmt)
    _add_bench(sub, fmt)
    _add_threads_option(parser)
    return parser


def _add_threads_option(parser: argparse.ArgumentParser) -> None:
    """--threads on every (sub)command: the one thread policy of threads.py."""
    from .threads import DEFAULT_THREADS, ENV_VAR

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _add_threads_option(sub)
            return
    parser.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                        help=f"BLAS / torch threads of this process (default ${ENV_VAR} or {DEFAULT_THREADS}: "
                             "small work is fastest on one thread, and one thread cannot spin against other processes)")


# ---------------------------------------------------------------------------------------
# trajdiffuser problem
# ---------------------------------------------------------------------------------------

def _add_problem(sub, fmt) -> None:
    p = sub.add_parser("problem", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="print a problem of the paper's sampling distribution as JSON",
                       description="Print problem INDEX of root seed SEED (the paper's Table 'sampled') as JSON.")
    p.add_argument("--seed", type=_seed, default=0, help="root seed (default 0)")
    p.add_argument("--index", type=_nonneg_int, default=0, help="problem index within the seed (default 0)")
    p.set_defaults(func=cmd_problem)


def cmd_problem(args: argparse.Namespace) -> int:
    from .problem import sample_problem

    print(sample_problem(args.seed, args.index).to_json())
    return EXIT_OK


# ---------------------------------------------------------------------------------------
# trajdiffuser solve
# ---------------------------------------------------------------------------------------

def _add_solve(sub, fmt) -> None:
    p = sub.add_parser("solve", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="solve a problem file by SCvx",
                       description="Solve the landing problem in PROBLEM.json by SCvx, cold or warm-started.")
    p.add_argument("problem", type=_nonempty, metavar="PROBLEM.json", help="problem file (see README: problem-file format)")
    p.add_argument("--init", type=_nonempty, metavar="GUESS.npz", help="warm start: an .npz with z (17 x K) and t_f")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    p.add_argument("--out", type=_nonempty, metavar="SOL.npz", help="write the solution (z, t_f, converged, iterations, status)")
    p.add_argument("--plot", type=_nonempty, metavar="FILE.png", help="write a figure of the trajectory")
    p.add_argument("--json", action="store_true", help="print one JSON object (the result summary) instead")
    _add_overwrite_arg(p, "--out and --plot")
    p.set_defaults(func=cmd_solve)


def cmd_solve(args: argparse.Namespace) -> int:
    from .layout import Trajectory
    from .optimizer import Settings, solve

    problem = _load_problem(args.problem)
    guess = Trajectory.load_npz(args.init) if args.init else None
    settings = Settings(solver=args.solver)
    _check_writable(args.plot, npz=(args.out,))
    _check_new_outputs(args.overwrite, args.out, args.plot)
    result = solve(problem, guess, settings)
    written = _write_outputs(result, problem, args.out, args.plot)
    if args.json:
        print(_dumps(result.summary()))
    else:
        print(format_summary(result, problem))
        for path in written:
            print(f"wrote {path}")
    return EXIT_OK if result.converged else EXIT_NOT_CONVERGED


def _load_problem(path: str):
    """Problem.load, with the file named in every error."""
    from .problem import Problem

    try:
        return Problem.load(path)
    except UserError as exc:
        if path in str(exc):
            raise
        raise UserError(f"{path}: {exc}") from None


FIGURE_SUFFIXES = (".png", ".svg", ".pdf")


def _check_writable(*figures: str | None, npz: tuple[str | None, ...] = ()) -> None:
    """Fail before the work, not after it, when an output cannot be written as named: its
    folder does not exist, it is a folder or a link, or its name does not end as what is
    written (.npz; a figure .png, .svg or .pdf), so that no input, store or model file is
    ever replaced by an output."""
    for p in (*figures, *npz):
        if p is None:
            continue
        if Path(p).is_dir():
            raise UserError(f"cannot write {p}: it is a folder; give a file name")
        if Path(p).is_symlink():
            raise UserError(f"cannot write {p}: it is a symbolic link; give the file's own path")
        parent = Path(p).resolve().parent
        if not parent.is_dir():
            raise UserError(f"cannot write {p}: {parent} is not a folder" if parent.exists()
                            else f"cannot write {p}: folder {parent} does not exist")
    for p in figures:
        if p is not None and Path(p).suffix.lower() not in FIGURE_SUFFIXES:
            raise UserError(f"cannot write {p}: a figure's name must end in {', '.join(FIGURE_SUFFIXES)}")
    for p in npz:
        if p is not None and Path(p).suffix.lower() != ".npz":
            raise UserError(f"cannot write {p}: an .npz archive is written, so the name must end in .npz")


def _add_overwrite_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help=f"replace {what} if it exists (default: refused, so that a finished result is never lost)")


def _check_new_outputs(overwrite: bool, *files: str | None, folder: str | None = None,
                       writes: tuple[str, ...] | None = None) -> None:
    """A finished output is not replaced unless --overwrite: refused before the work when a
    file to write exists, or the output folder holds what the command writes (`writes`, its
    file names; None: anything, for commands whose folder is all theirs)."""
    if folder is not None and Path(folder).exists() and not Path(folder).is_dir():
        raise UserError(f"--out {folder}: it is a file, not a folder")
    if overwrite:
        return
    for p in files:
        if p is not None and Path(p).exists() and not Path(p).is_dir():
            raise UserError(f"{p} exists: give another name, or --overwrite to replace it")
    if folder is None or not Path(folder).is_dir():
        return
    if writes is not None:
        earlier = [name for name in writes if (Path(folder) / name).exists()]
        if earlier:
            raise UserError(f"{folder} holds an earlier run's results ({', '.join(earlier)}): give another "
                            f"--out DIR, or --overwrite to replace them")
    elif any(Path(folder).iterdir()):
        raise UserError(f"{folder} is not empty: give another --out DIR, or --overwrite to write into it")


def _write_outputs(result, problem, out: str | None, plot: str | None) -> list[Path]:
    from .artifacts import save_solution

    if result.trajectory is None:
        for flag, path in (("--out", out), ("--plot", plot)):
            if path is not None:
                print(f"{PROG}: {result.status}, no trajectory: {flag} {path} not written", file=sys.stderr)
        return []
    written = []
    if out is not None:
        written.append(save_solution(result, out, problem))
    if plot is not None:
        from .plotting import plot_trajectory  # matplotlib: ~0.5 s of start-up, only when a figure is asked for

        title = f"{result.status} ({result.iterations} SCvx iterations, {result.solver})"
        written.append(plot_trajectory(result.trajectory, plot, problem, title=title))
    return written


def format_summary(result, problem=None) -> str:
    """A short human-readable summary of a SolveResult."""
    start = "warm start" if result.warm_start else "cold start"
    rows = [("status", f"{result.status} ({result.iterations} iterations, {result.solver}, {start})")]
    if result.trajectory is not None:
        fuel = "" if problem is None else f"  (fuel used {problem.m_wet - result.m_final:.4g})"
        rows += [("t_f", f"{result.t_f:.6g}"), ("final mass", f"{result.m_final:.6g}{fuel}")]
    rows.append(("wall time", f"{result.wall_s:.3f} s  (discretize {result.time_discretize_s:.3f}, "
                              f"subproblem {result.time_solve_s:.3f}, check {result.time_check_s:.3f}, "
                              f"other {result.time_other_s:.3f})"))
    if result.check is not None:
        c = result.check
        rows.append(("nonlinear check", f"{'passed' if c.passed else 'FAILED'}: terminal position error "
                                        f"{c.terminal_position_error:.2e}, velocity {c.terminal_velocity_error:.2e}, "
                                        f"node state {c.max_node_state_error:.2e}, "
                                        f"constraint violation {c.max_constraint_violation:.2e}"))
    if not result.converged and result.reason:
        rows.append(("reason", result.reason))
    return _table(rows)


# ---------------------------------------------------------------------------------------
# trajdiffuser land
# ---------------------------------------------------------------------------------------

def _add_land(sub, fmt) -> None:
    p = sub.add_parser("land", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="the main job: solve a problem warm-started by TrajDiffuser",
                       description="Draw N warm starts from TrajDiffuser conditioned on the problem, rank them "
                                   "(dynamics defect + constraint violation), warm-start SCvx from the best (then "
                                   "the next best), and fall back to a cold start if none converges. Writes "
                                   "DIR/solution.npz, DIR/report.json, DIR/problem.json and, with --plot, "
                                   "DIR/trajectory.png.")
    p.add_argument("problem", type=_nonempty, metavar="PROBLEM.json", help="problem file (see README: problem-file format)")
    p.add_argument("--samples", type=_positive_int, default=8, help="warm starts to draw (default 8)")
    p.add_argument("--tries", type=_positive_int, default=2, help="best samples tried before the cold fallback (default 2)")
    p.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    p.add_argument("--seed", type=_seed, default=0, help="sampling seed (default 0)")
    p.add_argument("--out", type=_nonempty, metavar="DIR", default="out/land", help="output folder (default out/land)")
    p.add_argument("--compare", action="store_true", help="also solve from a cold start and report both")
    p.add_argument("--plot", action="store_true", help="also draw DIR/trajectory.png (~1 s: matplotlib)")
    _add_project_arg(p, "each tried sample before its solve (default: land's, guidance.DEFAULT_PROJECT)", None)
    _add_compose_args(p, steps_default=f"{LAND_STEPS} DDIM steps; composed, {LAND_COMPOSED_STEPS} reverse steps",
                      land=True)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    _add_overwrite_arg(p, "the results in DIR")
    p.set_defaults(func=cmd_land)


def _add_project_arg(p: argparse.ArgumentParser, what: str, default: int | None = 0) -> None:
    p.add_argument("--project", type=_nonneg_int, default=default, metavar="N",
                   help=f"Gauss-Newton steps onto the nonlinear dynamics for {what}")


SAMPLER_CHOICES = SAMPLER_NAMES


def _add_compose_args(p: argparse.ArgumentParser,
                      steps_default: str = f"ddim {DDIM_STEPS} guided, {DDIM_STEPS_UNGUIDED} unguided; reverse "
                                          f"{REVERSE_STEPS}; ddpm all T (1000); MCMC {MCMC_LEVELS} levels",
                      land: bool = False) -> None:
    p.add_argument("--compose", metavar="SPEC",
                   help="sample a composed energy (C-TrajDiffuser): product:stc_aoa, negation:stc_aoa, product:drag, product:dynamics, "
                        "op:term[,term] or a .json/.toml spec file (README: composition)")
    default = "auto" if land else None
    p.add_argument("--sampler", choices=(("auto",) if land else ()) + SAMPLER_CHOICES, default=default,
                   help=("auto (default): the model's distilled one-step sampler if it has one, else ddim; " if land
                         else f"default: ddim; with --compose {COMPOSED_SAMPLER}, or {NEGATION_SAMPLER} for a negation; ")
                        + "ddim / ddpm reverse diffusion; distilled = one network pass (trajdiffuser distill; "
                          "conditioned only); reverse = ddim on the composed energy; "
                          "ula / mala / hmc = annealed MCMC (Du et al. 2023)")
    p.add_argument("--steps", type=_positive_int, help=f"reverse steps or MCMC levels (default: {steps_default})")
    p.add_argument("--mcmc-steps", type=_int_in(0, 1000), default=MCMC_STEPS, help=f"MCMC steps per level (default {MCMC_STEPS})")
    p.add_argument("--step-size", type=_positive_float, default=STEP_SIZE, help=f"MCMC step size factor (default {STEP_SIZE})")
    p.add_argument("--step-scale", choices=STEP_SCALES, default=STEP_SCALE,
                   help=f"MCMC step h_t = step-size x (1 - alpha_bar_t) | beta_t | 1 (default {STEP_SCALE})")
    p.add_argument("--leapfrog", type=_int_in(1, 1000), default=LEAPFROG, help=f"HMC leapfrog steps (default {LEAPFROG})")
    if not land:
        p.add_argument("--guidance", type=float, metavar="W",
                       help=f"classifier-free guidance of the model's energy on a conditioned draw, eps_c + W (eps_c - "
                            f"eps_u), by ddim / ddpm or as a composition's term (default {GUIDANCE}; 0: none)")
        _add_guidance_below_arg(p, "the model's own ddim / ddpm are guided")
        p.add_argument("--spacing", type=float, metavar="P",
                       help=f"ddim, reverse ddim and the MCMC levels: step t_i = T (i / steps)^P, P in [1, 4], "
                            f"denser at low noise for P > 1 (default {DDIM_SPACING}; 1: evenly spaced)")


def _add_guidance_below_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--guidance-below", type=_int_in(0, 100000), metavar="T",
                   help=f"{what} only at diffusion levels t <= T, where the draw is a posed problem (default "
                        f"{GUIDANCE_BELOW}; 999, the schedule's last level: every level)")


def _compose_from_args(args: argparse.Namespace):
    """(spec or None, SamplerSettings or None): None, None means the model's own sampler
    (sampling_plan.composed_request decides)."""
    from .compose import parse_spec
    from .sampling_plan import composed_request

    compose = parse_spec(args.compose) if args.compose else None
    return compose, composed_request(args.sampler, args.steps, compose, mcmc_steps=args.mcmc_steps,
                                     step_size=args.step_size, step_scale=args.step_scale, leapfrog=args.leapfrog)


def cmd_land(args: argparse.Namespace) -> int:
    from .artifacts import LAND_OUTPUTS
    from .diffusion import TrajDiffuser
    from .guidance import LandSettings, land
    from .optimizer import Settings

    problem = _load_problem(args.problem)
    _check_new_outputs(args.overwrite, folder=args.out, writes=LAND_OUTPUTS)
    model = TrajDiffuser.load(args.model)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    compose, sampling = _compose_from_args(args)
    settings = LandSettings(samples=args.samples, tries=args.tries, seed=args.seed, solver=Settings(solver=args.solver),
                            project=LandSettings.project if args.project is None else args.project,
                            steps=args.steps, sampler=args.sampler, compose=compose, sampling=sampling)
    outcome = land(problem, model, settings, compare=args.compare)
    from .artifacts import write_land_outputs

    paths = write_land_outputs(outcome, problem, args.out, plot=args.plot)
    summary = outcome.summary()
    if args.json:
        print(_dumps(summary))
    else:
        print(format_land_summary(summary))
        for path in paths:
            print(f"wrote {path}")
    return EXIT_OK if outcome.converged else EXIT_NOT_CONVERGED


def format_land_summary(s: dict) -> str:
    how = "cold start (fallback: no warm start converged)" if s["fallback"] else "TrajDiffuser warm start"
    rows = [("status", f"{s['status']} via {how}"), ("t_f", _fmt(s["t_f"])), ("final mass", _fmt(s["m_final"])),
            ("iterations", f"{s['iterations']} (all solves: {s['iterations_total']})"),
            ("sampling", f"{s['sample_s']:.3f} s for {s['samples']} samples"), ("solve", f"{s['solve_s']:.3f} s"),
            ("wall", f"{s['wall_s']:.3f} s"),
            ("start-up", f"{s['startup_s']:.3f} s, once per process (model load, subproblem set-up, kernel load)")]
    how = s.get("sampling") or {}
    if how.get("sampler"):
        accept = f", MCMC acceptance {how['mean_accept']:.2f}" if how.get("mean_accept") is not None else ""
        steps = " (one network pass)" if how["sampler"] == "distilled" else f" x {how['steps']}"
        project = f", {how['project']} Gauss-Newton steps onto the dynamics" if how.get("project") else ""
        rows.append(("warm starts", f"{how.get('compose') or 'model alone'}, {how['sampler']}{steps}{project}{accept}"))
    if not s["in_distribution"]:
        rows.append(("note", "out of the training distribution: " + ", ".join(s["out_of_distribution_fields"])))
    if s.get("cold"):
        c = s["cold"]
        rows.append(("cold start", f"{c['status']}, t_f {_fmt(c['t_f'])}, {c['iterations']} iterations, "
                                   f"{c['wall_s']:.3f} s"))
    if s["reason"]:
        rows.append(("reason", s["reason"]))
    return _table(rows)


# ---------------------------------------------------------------------------------------
# trajdiffuser demo
# ---------------------------------------------------------------------------------------

def _add_demo(sub, fmt) -> None:
    p = sub.add_parser("demo", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="the main job (land) on the built-in example problem, with the shipped model",
                       description="Run `land` on the built-in problem (trajdiffuser.demo.DEFAULT_PROBLEM) with "
                                   "the shipped model, next to a cold start; write DIR/problem.json, "
                                   "DIR/solution.npz, DIR/trajectory.png, DIR/report.json.")
    p.add_argument("--out", type=_nonempty, metavar="DIR", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    _add_overwrite_arg(p, "the results in DIR")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from .artifacts import LAND_OUTPUTS
    from .demo import run_demo
    from .guidance import LandSettings
    from .optimizer import Settings

    _check_new_outputs(args.overwrite, folder=args.out, writes=LAND_OUTPUTS)
    outcome, paths = run_demo(args.out, LandSettings(solver=Settings(solver=args.solver)))
    print(format_land_summary(outcome.summary()))
    for path in paths:
        print(f"wrote {path}")
    return EXIT_OK if outcome.converged else EXIT_NOT_CONVERGED


# ---------------------------------------------------------------------------------------
# trajdiffuser generate / data
# ---------------------------------------------------------------------------------------

def _add_generate(sub, fmt) -> None:
    p = sub.add_parser("generate", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="solve sampled problems into a dataset store (parallel, resumable)",
                       description="Solve problems 0..N-1 of root seed SEED (the paper's distribution) into the "
                                   "Zarr store DATA. Rerunning the same command resumes; other arguments are "
                                   "refused. Failed and infeasible problems are kept as records.")
    p.add_argument("--n", type=_positive_int, required=True, help="number of problems")
    p.add_argument("--seed", type=_seed, required=True, help="root seed")
    p.add_argument("--out", type=_nonempty, metavar="DATA", required=True, help="store directory (created, or resumed)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="worker processes (default 2; with --executor ray: the Ray cluster's CPUs)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local process pool or Ray")
    p.add_argument("--ray-address", type=_nonempty, metavar="ADDR",
                   help="Ray cluster address, or 'local' for a private instance (default: as ray.init(): "
                        "RAY_ADDRESS, else a cluster `ray start` started on this machine, else a private one)")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    p.add_argument("--stc-aoa", action="store_true", help="add the angle-of-attack cSTC (V_alpha 2, 10 deg)")
    p.add_argument("--dynamics", choices=("6dof", "drag3dof"), default="6dof",
                   help="6dof: solve by SCvx (default); drag3dof: simulate the paper's 3-DoF drag model under "
                        "PD control from each problem's r0, v0 (rows r, v, T; for `--compose product:drag`)")
    p.add_argument("--time-limit", type=float, default=20.0, metavar="S",
                   help="per-problem time limit in seconds (default 20); a worker hung past 2x+10 s is replaced")
    _add_warm_start_arg(p)
    p.add_argument("--distribution", type=_nonempty, metavar="FILE.json",
                   help="draw from other ranges than the paper's: a JSON object of [low, high] per field to "
                        "replace, e.g. {\"T_max\": [9, 10]} (fields as in Distribution)")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object")
    p.set_defaults(func=cmd_generate)


WARM_START_HELP = ("TrajDiffuser draws each problem's initial guess (the shipped model, or MODEL_DIR); a guess "
                   "that does not converge falls back to the cold start")


def _add_warm_start_arg(p: argparse.ArgumentParser, help: str = WARM_START_HELP) -> None:
    p.add_argument("--warm-start", nargs="?", const="", metavar="MODEL_DIR", help=help)


def cmd_generate(args: argparse.Namespace) -> int:
    from .dataset import GenerateConfig, Interrupted, generate
    from .problem import PAPER_DISTRIBUTION, Distribution
    from .progress import CountsProgress

    if not args.time_limit > 0:
        raise UserError(f"--time-limit must be > 0 seconds, got {args.time_limit}")
    # --workers unset: 2 local processes; on Ray, as many tasks as the cluster has CPUs (None)
    workers = args.workers if args.workers is not None else (None if args.executor == "ray" else 2)
    config = GenerateConfig(n=args.n, seed=args.seed, out=args.out, workers=workers, executor=args.executor,
                            ray_address=args.ray_address, solver=args.solver, stc_aoa=args.stc_aoa,
                            time_limit_s=args.time_limit, dynamics=args.dynamics,
                            distribution=Distribution.from_file(args.distribution) if args.distribution
                            else PAPER_DISTRIBUTION)
    guesses = None
    if args.warm_start is not None:
        from .warm_starts import WarmStarts

        guesses = WarmStarts(args.warm_start)
    try:
        with CountsProgress("generate") as progress:
            summary = generate(config, progress, guesses=guesses)
    except Interrupted as exc:
        s = exc.summary
        print(f"{PROG}: interrupted; {s.n_skipped + s.n_solved} of {s.n_requested} records are in {s.path}. "
              f"Run the same command to resume.", file=sys.stderr)
        return 130
    if args.json:
        print(_dumps(summary.to_dict()))
    else:
        counts = ", ".join(f"{k} {v}" for k, v in summary.counts.items() if v) or "nothing to do"
        starts = ""
        if args.warm_start is not None:
            starts = (f"; converged from the warm start {summary.starts.get('warm', 0)}, "
                      f"by the cold fallback {summary.starts.get('cold_fallback', 0)}")
        print(f"{summary.path}: solved {summary.n_solved} ({counts}), {summary.n_skipped} already stored; "
              f"{summary.wall_s:.1f} s, {summary.rate_converged:.2f} converged/s{starts}")
    return EXIT_OK


def _add_data(sub, fmt) -> None:
    p = sub.add_parser("data", formatter_class=fmt, help="inspect a dataset store (info, plot)",
                       description="Inspect a dataset store made by `trajdiffuser generate`.")
    kinds = p.add_subparsers(dest="data", required=True, metavar="ACTION")
    i = kinds.add_parser("info", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="counts, t_f and iteration statistics, fingerprint",
                         description="Counts per status, t_f / iteration / wall statistics of converged "
                                     "records, and a fingerprint (SHA-256 over the records in index order).")
    i.add_argument("data", type=_nonempty, metavar="DATA", help="store directory")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_data_info)
    pl = kinds.add_parser("plot", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                          help="the paper's 'numerical optimizer' panels for the first N converged trajectories",
                          description="3-D positions, mass, velocity, quaternion, angular velocity and thrust "
                                      "over time for the first N converged trajectories (index order).")
    pl.add_argument("data", type=_nonempty, metavar="DATA", help="store directory")
    pl.add_argument("--out", type=_nonempty, metavar="FILE.png", required=True, help="PNG to write")
    pl.add_argument("--n", type=_positive_int, default=50, help="number of trajectories (default 50)")
    _add_overwrite_arg(pl, "--out")
    pl.set_defaults(func=cmd_data_plot)


def cmd_data_info(args: argparse.Namespace) -> int:
    from .dataset import TrajectoryStore

    info = TrajectoryStore.open(args.data).info()
    print(_dumps(info) if args.json else _table(list(_flatten(info))))
    return EXIT_OK


def cmd_data_plot(args: argparse.Namespace) -> int:
    from .dataset import TrajectoryStore
    from .layout import Trajectory
    from .plotting import Curves, plot_trajectories

    _check_writable(args.out)
    _check_new_outputs(args.overwrite, args.out)
    store = TrajectoryStore.open(args.data)
    data = store.read("converged", fields=["z", "t_f"])
    if len(data["t_f"]) == 0:
        raise UserError(f"{args.data}: no converged trajectories to plot")
    pairs = list(zip(data["z"][: args.n], data["t_f"][: args.n]))
    if store.meta.get("rows"):  # a partial model's store (drag3dof): the other rows are NaN, drawn as gaps
        trajs, title = [Curves(z, t) for z, t in pairs], f"{store.meta['dynamics']} model (rows {', '.join(store.meta['rows'])})"
    else:
        trajs, title = [Trajectory(z, t) for z, t in pairs], "numerical optimizer"
    print(f"wrote {plot_trajectories(trajs, args.out, title=title)}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------
# trajdiffuser train / sample
# ---------------------------------------------------------------------------------------

def _add_train(sub, fmt) -> None:
    p = sub.add_parser("train", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="train TrajDiffuser on a dataset store (checkpoints, exact resume)",
                       description="Train the energy-parameterized diffusion model on the converged trajectories "
                                   "of DATA. Writes MODEL_DIR/model.{json,safetensors} (EMA weights), the training "
                                   "state for --resume, and MODEL_DIR/loss.png.")
    p.add_argument("--data", type=_nonempty, metavar="DATA", required=True, help="dataset store (trajdiffuser generate)")
    p.add_argument("--out", type=_nonempty, metavar="MODEL_DIR", required=True, help="model directory")
    p.add_argument("--arch", choices=("unet1d", "unet2d"), help="backbone (default unet1d)")
    _add_training_args(p, batch=50, seed_help="training seed", out="MODEL_DIR")
    p.add_argument("--dims", type=_dims, metavar="C1,C2,...",
                   help="channels per U-Net level (default: the architecture's, 32,64,128 for unet1d)")
    p.add_argument("--scaler-from", type=_nonempty, metavar="MODEL_DIR",
                   help="take this model's scaler instead of fitting one: for a drag3dof store, the model it "
                        "will be composed with (default: the shipped TrajDiffuser); for a full store, a model "
                        "whose scaled space the new one keeps (so partial models trained for it still compose)")
    p.add_argument("--physics", type=_nonneg_float, metavar="W",
                   help="weight of the dynamics defect of the denoised estimate x0(x_t) in the loss (default 0)")
    p.add_argument("--physics-t-max", type=_positive_int, metavar="T",
                   help="the physics term only on examples below diffusion step T (default: every step)")
    p.add_argument("--physics-first-interval", type=_nonneg_float, metavar="W",
                   help="weight of the first interval (from the inpainted initial state) in the physics term "
                        "(default 1)")
    p.add_argument("--physics-chain", type=_nonneg_float, metavar="W",
                   help="weight of the dynamics defect of the samples the default DDIM's last steps draw "
                        "from noised examples, differentiated through the steps (default 0)")
    p.add_argument("--physics-chain-guidance", type=_nonneg_float, metavar="W",
                   help="classifier-free guidance of those steps (default 0: unguided; the draws' default "
                        "is 1, at twice the steps' cost)")
    p.add_argument("--physics-chain-steps", type=_int_in(1, DDIM_STEPS), metavar="N",
                   help=f"how many of the default DDIM's last steps the chain term runs (default {CHAIN_STEPS}; "
                        "each costs a network pass of a quarter of the batch)")
    p.add_argument("--init-from", type=_nonempty, metavar="MODEL_DIR",
                   help="start from this model's weights and scaler (a fine-tune; its architecture is kept)")
    p.add_argument("--omega-from-torque", action="store_const", const=True,
                   help="the angular rate as the integral of the thrust's torque: the omega rows after node 0 "
                        "hold its residual to that integral (zero for this vehicle), in a scaled space of their own")
    p.add_argument("--states-from-thrust", action="store_const", const=True,
                   help="the states after node 0 as the simulation of the thrust by the equations of motion: "
                        "a draw is its thrust, t_f and initial state, and only its last interval can miss the "
                        "dynamics (what the simulation misses of the final conditions)")
    p.add_argument("--physics-estimate-t-f", action="store_const", const=True,
                   help="the physics terms at the estimate's own t_f (default: the training example's)")
    p.add_argument("--t-f-weight", type=_nonneg_float, metavar="W",
                   help="weight of the t_f row in the denoising loss (default 1)")
    p.add_argument("--cond-dropout", type=_open_fraction, metavar="P",
                   help="fraction in (0, 1) of the examples trained without their condition: the paper's "
                        "unconditional model, and classifier-free guidance's second term (default 0.1; a model "
                        "of part of the trajectory, e.g. drag3dof, has no condition and ignores it)")
    p.add_argument("--physics-t-f-detached", action="store_const", const=True,
                   help="with --physics-estimate-t-f: the physics terms move the thrust only, not the estimate's "
                        "t_f (learned from the denoising loss alone)")
    p.add_argument("--t-f-held-below", type=_int_in(0, 1000), metavar="T",
                   help="t_f drawn down to diffusion step T and then held by the samplers: trained with t_f "
                        "clean below T, so the low-noise steps refine the thrust for it (default: the "
                        "--init-from model's, else 0, never held)")
    p.add_argument("--t-f-head", action="store_const", const=True,
                   help="t_f's energy from a regression of t_f onto the problem (an MLP head) instead of the "
                        "U-Net; a head the --init-from model lacks starts from a fit of the data's t_f (~1 min)")
    p.add_argument("--json", action="store_true", help="print the final summary as one JSON object")
    p.set_defaults(func=cmd_train)


def _dims(text: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated channel counts such as 32,64,128, got {text!r}")
    if not dims or min(dims) < 1:
        raise argparse.ArgumentTypeError(f"channel counts must be >= 1, got {text!r}")
    return dims


def cmd_train(args: argparse.Namespace) -> int:
    from .diffusion.loop import TrainInterrupted, saved_settings
    from .diffusion.train import RESUME_TAKES, TrainConfig, Trainer
    from .progress import LossProgress

    given = {"arch": args.arch, "steps": args.steps, "batch": args.batch, "lr": args.lr, "seed": args.seed,
             "scaler_from": args.scaler_from, "net": {"dims": list(args.dims)} if args.dims else None,
             "physics": args.physics, "physics_t_max": args.physics_t_max,
             "physics_first_interval": args.physics_first_interval, "physics_chain": args.physics_chain,
             "physics_chain_guidance": args.physics_chain_guidance,
             "physics_chain_steps": args.physics_chain_steps, "init_from": args.init_from,
             "omega_from_torque": args.omega_from_torque, "states_from_thrust": args.states_from_thrust,
             "physics_estimate_t_f": args.physics_estimate_t_f, "t_f_weight": args.t_f_weight,
             "physics_t_f_detached": args.physics_t_f_detached, "t_f_held_below": args.t_f_held_below,
             "t_f_head": args.t_f_head, "cond_dropout": args.cond_dropout}
    # on --resume an option left out is the run's own (one given differently is refused, but --steps)
    saved = saved_settings(args.out, RESUME_TAKES) if args.resume else {}
    config = TrainConfig(data=args.data, out=args.out, device=args.device,
                         **{**saved, **{k: v for k, v in given.items() if v is not None}})
    trainer = Trainer(config, resume=args.resume, overwrite=args.overwrite)
    try:
        with LossProgress("train", start=trainer.step, total=config.steps) as progress:
            summary = trainer.run(progress)
    except TrainInterrupted as exc:
        print(f"{PROG}: interrupted at step {exc.step}; checkpoint saved in {args.out}. "
              f"Resume with the same command plus --resume.", file=sys.stderr)
        return 130
    print(_dumps(summary) if args.json else _table(list(_flatten(summary))))
    return EXIT_OK


def _add_distill(sub, fmt) -> None:
    p = sub.add_parser("distill", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="distill the model's few-step DDIM sampler into a one-step sampler for warm starts",
                       description="Draw (start noise, DDIM sample) pairs from the teacher for the problems of DATA "
                                   "(resumable by chunk), then train a student network to map one to the other "
                                   "(EMA, validation on the store's validation problems, exact --resume). Writes "
                                   "OUT/student.{json,safetensors}; in TEACHER/distilled (the default OUT) "
                                   "`land` and `sample --sampler distilled` find it.")
    p.add_argument("--data", type=_nonempty, metavar="DATA", required=True, help="the teacher's training store (its problems)")
    p.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="the teacher (default: the shipped model)")
    p.add_argument("--out", type=_nonempty, metavar="DIR", help="output directory (default: MODEL_DIR/distilled)")
    p.add_argument("--teacher-steps", type=_positive_int,
                   help=f"DDIM steps of the teacher (default {LAND_STEPS}, land's)")
    p.add_argument("--noises", type=_int_in(1, 1024), help="start noises per problem (default 8)")
    p.add_argument("--problems", type=_positive_int, help="use the store's first N feasible problems (default: all)")
    p.add_argument("--physics", type=_nonneg_float, metavar="W",
                   help="weight of the dynamics-defect loss on the student's samples (default 0: plain distillation)")
    p.add_argument("--t-f-weight", type=_nonneg_float, metavar="W",
                   help="weight of the t_f row in the distillation MSE (default 1; raise it with --physics, "
                        "whose defect also pulls on t_f)")
    p.add_argument("--optimum-weight", type=_nonneg_float, metavar="W",
                   help="weight of the MSE to the optimizer's solution of each pair's problem, where DATA has one "
                        "(default 0: the teacher's samples only)")
    p.add_argument("--optimum-t-f-weight", type=_nonneg_float, metavar="W",
                   help="weight of the t_f row in the MSE to the optimizer's solution (default: --t-f-weight's)")
    p.add_argument("--init-from", type=_nonempty, metavar="DIR",
                   help="start from the student in DIR (an earlier distill OUT of the same teacher) and use its pairs")
    p.add_argument("--extra-data", type=_nonempty, metavar="DATA", action="append", default=[],
                   help="another store whose problems join the pairs (repeatable), e.g. a region of the problem "
                        "space DATA rarely reaches (`generate --distribution`)")
    _add_training_args(p, batch=256, seed_help="seed of the pairs and of training", out="OUT")
    p.add_argument("--json", action="store_true", help="print the final summary as one JSON object")
    p.set_defaults(func=cmd_distill)


def _add_training_args(p: argparse.ArgumentParser, batch: int, seed_help: str, out: str) -> None:
    """The optimizer-run options train and distill share. Their defaults (None here) are the
    library config's, or on --resume the saved run's."""
    p.add_argument("--steps", type=_positive_int, help="total optimizer steps (default 20000)")
    p.add_argument("--batch", type=_positive_int, help=f"batch size (default {batch})")
    p.add_argument("--lr", type=float, help="peak learning rate, a finite number > 0 (default 1e-3)")
    p.add_argument("--seed", type=_seed, help=f"{seed_help} (default 0)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help=f"continue the run in {out} exactly where it stopped, with the settings it was "
                            f"started with: options left out take the run's values, and only --steps may "
                            f"differ (to extend the run)")
    again.add_argument("--overwrite", action="store_true",
                       help=f"replace the model or run in {out} (refused without this when {out} holds one)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="device (default cpu)")


def cmd_distill(args: argparse.Namespace) -> int:
    from .diffusion.distill import DistillConfig, Distiller
    from .diffusion.loop import TrainInterrupted, saved_settings
    from .progress import LossProgress, StepsProgress

    given = {"steps": args.steps, "batch": args.batch, "lr": args.lr, "seed": args.seed,
             "teacher_steps": args.teacher_steps, "noises": args.noises, "problems": args.problems,
             "physics": args.physics, "t_f_weight": args.t_f_weight, "optimum_weight": args.optimum_weight,
             "optimum_t_f_weight": args.optimum_t_f_weight, "init_from": args.init_from,
             "extra_data": tuple(args.extra_data) or None}
    # on --resume an option left out is the run's own (one given differently is refused, but --steps);
    # otherwise DistillConfig's default
    out = DistillConfig(data=args.data, teacher=args.model, out=args.out).out_dir()
    saved = saved_settings(out, tuple(given)) if args.resume else {}
    settings = {**saved, **{k: v for k, v in given.items() if v is not None}}
    settings["extra_data"] = tuple(settings.get("extra_data") or ())  # saved as a JSON list
    config = DistillConfig(data=args.data, teacher=args.model, out=args.out, device=args.device, **settings)
    distiller = Distiller(config, resume=args.resume, overwrite=args.overwrite)
    try:
        with StepsProgress("teacher pairs") as progress:
            distiller.make_pairs(progress)
        with LossProgress("distill", start=distiller.step, total=config.steps) as progress:
            summary = distiller.run(progress)
    except (KeyboardInterrupt, TrainInterrupted) as exc:
        where = f"at step {exc.step}" if isinstance(exc, TrainInterrupted) else "while drawing the teacher pairs"
        print(f"{PROG}: interrupted {where}; what finished is saved in {distiller.out}. "
              f"Resume with the same command plus --resume.", file=sys.stderr)
        return 130
    print(_dumps(summary) if args.json else _table(list(_flatten(summary))))
    return EXIT_OK


def _add_sample(sub, fmt) -> None:
    p = sub.add_parser("sample", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="sample trajectories from TrajDiffuser (conditioned on a problem, or not)",
                       description="Draw N trajectories. With --problem they satisfy its boundary conditions "
                                   "(inpainting) and are conditioned on its vehicle limits and initial state; without, they are "
                                   "unconditional, as in the paper. SAMPLES.npz holds z (N x 17 x K) and t_f (N), "
                                   "in physical (non-dimensional problem) units.")
    p.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    p.add_argument("--problem", type=_nonempty, metavar="P.json", help="problem to condition on")
    p.add_argument("--n", type=_positive_int, default=16, help="number of samples (default 16)")
    _add_compose_args(p)
    _add_project_arg(p, "each sample, after sampling (needs --problem; default 0)")
    p.add_argument("--seed", type=_seed, default=0, help="sampling seed (default 0)")
    p.add_argument("--out", type=_nonempty, metavar="SAMPLES.npz", required=True, help="where to write the samples")
    p.add_argument("--json", action="store_true", help="print one JSON object (n, wall_s, ...)")
    _add_overwrite_arg(p, "--out")
    p.set_defaults(func=cmd_sample)


def cmd_sample(args: argparse.Namespace) -> int:
    from .diffusion import TrajDiffuser

    _check_writable(npz=(args.out,))
    _check_new_outputs(args.overwrite, args.out)
    problem = _load_problem(args.problem) if args.problem else None
    model = TrajDiffuser.load(args.model)
    from .compose import describe, draw

    compose, sampling = _compose_from_args(args)
    result = draw(model, problem, args.n, seed=args.seed, steps=args.steps, sampler=args.sampler,
                  compose=compose, sampling=sampling, project=args.project, guidance=args.guidance,
                  spacing=args.spacing, guidance_below=args.guidance_below)
    extra = {}
    if sampling is not None:  # composed or MCMC sampling (a composition always comes with its settings)
        extra = {"compose": describe(compose) if compose else None, "sampling": sampling.to_dict(model),
                 "mcmc": result.stats or None}
    from .layout import save_npz_atomic

    save_npz_atomic(args.out, z=result.z, t_f=result.t_f)
    report = {"n": args.n, "wall_s": result.wall_s, "sampler": result.sampler, "steps": result.steps,
              "spacing": result.spacing, "guidance": result.guidance, "guidance_below": result.guidance_below,
              "conditional": result.conditional, "out": args.out,
              "t_f_median": float(np.median(result.t_f)), **extra}
    if report.get("mcmc"):
        report["mcmc"] = {"mean_accept": report["mcmc"].get("mean_accept"), "levels": len(report["mcmc"]["levels"])}
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def _add_evaluate(sub, fmt) -> None:
    p = sub.add_parser("evaluate", formatter_class=fmt, help="measure sample quality on held-out problems")
    kinds = p.add_subparsers(dest="evaluate", required=True, metavar="WHAT")
    s = kinds.add_parser("samples", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="TrajDiffuser samples vs the optimizer on held-out problems",
                         description="For the first P converged problems of a held-out store, draw S conditioned "
                                     "samples each; report dynamics violation per state group against a straight-"
                                     "line guess, t_f error against the optimizer, quaternion-norm and mass-increase "
                                     "violations (physical units). Writes DIR/evaluation.json, "
                                     "DIR/dynamics_violation.png, DIR/comparison.png.")
    s.add_argument("--data", type=_nonempty, metavar="DATA", required=True, help="held-out dataset store")
    s.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    s.add_argument("--problems", type=_positive_int, default=20, help="held-out problems (default 20)")
    s.add_argument("--samples", type=_positive_int, default=10, help="samples per problem (default 10)")
    _add_project_arg(s, "each sample, after sampling (default 0)")
    _add_compose_args(s)
    s.add_argument("--seed", type=_seed, default=0, help="sampling seed (default 0)")
    s.add_argument("--out", type=_nonempty, metavar="DIR", required=True, help="output folder")
    s.add_argument("--json", action="store_true", help="print the report as one JSON object")
    _add_overwrite_arg(s, "the results in DIR")
    s.set_defaults(func=cmd_evaluate_samples)
    c = kinds.add_parser("compose", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="C-TrajDiffuser: STC violation, warm starts with the STC, error bound, drag",
                         description="The paper's composition experiments: STC violation % of 50 unconditional "
                                     "samples (alone, product, negation, with annealed MALA), their dynamics "
                                     "violation, STC-enabled SCvx warm-started from composed vs uncomposed samples "
                                     "vs cold, the error bound of the paper's Eq. (24) for T = 200..800, and the product with "
                                     "the 3-DoF drag model. Writes DIR/compose.json and figures.")
    c.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    c.add_argument("--drag-model", type=_nonempty, metavar="MODEL_DIR", help="drag model (default: the shipped one)")
    c.add_argument("--data", type=_nonempty, metavar="DATA", help="store of optimizer trajectories for the bound (default: solve 50)")
    c.add_argument("--budget", choices=("small", "full"), default="full",
                   help="full: the paper's 50 samples, DDPM 1000 (default); small: a quick check")
    c.add_argument("--seed", type=_seed, default=0, help="sampling seed (default 0)")
    c.add_argument("--out", type=_nonempty, metavar="DIR", default="out/compose", help="output folder (default out/compose)")
    c.add_argument("--json", action="store_true", help="print the report as one JSON object")
    _add_overwrite_arg(c, "the results in DIR")
    c.set_defaults(func=cmd_evaluate_compose)
    o = kinds.add_parser("optimality", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="degree of optimality: the paper's Table 4, with its numbers",
                         description="MSE per variable between each of N samples and the local optimum SCvx reaches "
                                     "warm-started from it (physical units, over the nodes). Protocols: paper (N "
                                     "unconditional samples, each posing its own problem with the widest bounds), "
                                     "paper-vehicle (the same, samples conditioned on the widest-bound vehicle), "
                                     "paper-data (the same, the optimizer's own solutions of N problems of the "
                                     "paper's distribution, root seed --seed, as the samples: the score of a model "
                                     "that draws the data exactly), "
                                     "conditional (a sample per held-out problem of --heldout-seed).")
    o.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    o.add_argument("--protocol", choices=("paper", "paper-vehicle", "paper-data", "conditional"), default="paper",
                   help="default paper")
    o.add_argument("--n", type=_positive_int, default=50,
                   help="samples (default 50, the paper's); paper-data: problems, of which those the optimizer "
                        "solves are the samples")
    o.add_argument("--seed", type=_seed, default=0, help="sampling seed (default 0); paper-data: the problems' root seed")
    o.add_argument("--heldout-seed", type=_seed, help="conditional: problems' root seed (default 2)")
    o.add_argument("--steps", type=_positive_int, help="DDIM steps (default: the sampler's)")
    o.add_argument("--sampler", choices=MODEL_SAMPLER_NAMES, default="ddim",
                   help="sampler of the conditioned samples (default ddim); in the paper protocols another "
                        "sampler redraws each trajectory for the problem its DDIM sample poses")
    _add_guidance_below_arg(o, "conditioned DDIM draws are guided")
    _add_project_arg(o, "each conditional sample before the warm start (default 0)")
    o.add_argument("--json", action="store_true", help="print the result as one JSON object")
    o.set_defaults(func=cmd_evaluate_optimality)


def cmd_evaluate_optimality(args: argparse.Namespace) -> int:
    from .diffusion import TrajDiffuser
    from .evaluate.paper import degree_of_optimality

    conditional, data = args.protocol == "conditional", args.protocol == "paper-data"
    if args.project and not conditional:
        raise UserError("--project needs --protocol conditional (a projection needs the problem's boundary values)")
    if args.heldout_seed is not None and not conditional:
        raise UserError("--heldout-seed needs --protocol conditional (the paper protocols pose no held-out problems)")
    if data and args.model:  # before loading one (the library refuses the other options)
        raise UserError("--protocol paper-data draws no samples: --model does not apply")
    model = None if data else TrajDiffuser.load(args.model)
    r = degree_of_optimality(model, n=args.n, seed=args.seed, steps=args.steps,
                             conditional_seed=(2 if args.heldout_seed is None else args.heldout_seed) if conditional else None,
                             project=args.project or 0, vehicle=args.protocol == "paper-vehicle",
                             sampler=args.sampler, guidance_below=args.guidance_below, data=data)
    if args.json:
        print(_dumps(r))
        return EXIT_OK
    rows = [(name, f"{v['mse']:.4f} +- {v['std']:.4f}  (paper {v['paper_mse']:g})  "
                   f"{'below' if v['below_paper'] else 'NOT below'}") if v["mse"] is not None else (name, "-")
            for name, v in r["table"].items()]
    if r["data"] is not None:
        rows.append(("data", f"{r['n_samples']} of {r['data']['n_problems']} problems solved {r['data']['statuses']}"))
    rows.append(("converged", f"{r['n_converged']} of {r['n_samples']} {r['statuses']}"))
    tt = r["thrust_and_time"]  # where the thrust rows' MSE comes from
    rows.append(("mean |T|, t_f", "-" if tt is None else
                 f"samples {tt['thrust_norm_sample_mean']:.2f}, {tt['t_f_sample_mean']:.2f}; "
                 f"optima {tt['thrust_norm_optimum_mean']:.2f}, {tt['t_f_optimum_mean']:.2f} "
                 f"(MSE of |T| {tt['thrust_norm_mse']:.2f}; t_f median ratio {tt['t_f_ratio_median']:.2f})"))
    rows.append(("every variable below the paper's", "yes" if r["all_below_paper"] else "no"))
    print(f"{r['protocol']}\n" + _table(rows))
    return EXIT_OK


def cmd_evaluate_compose(args: argparse.Namespace) -> int:
    from .compose import load_drag_model
    from .diffusion import TrajDiffuser
    from .evaluate.compose import evaluate_compose

    _check_new_outputs(args.overwrite, folder=args.out)
    model = TrajDiffuser.load(args.model)
    drag = load_drag_model(args.drag_model, model)
    report = evaluate_compose(model, args.out, budget=args.budget, data=args.data, seed=args.seed, drag_model=drag,
                              progress=lambda label: print(f"evaluate compose: {label} done", file=sys.stderr))
    if args.json:
        print(_dumps(report))
    else:
        print(format_compose_summary(report))
    return EXIT_OK


def format_compose_summary(r: dict) -> str:
    rows = []
    for key in ("stc", "stc_stress"):
        s = r[key]
        for name, row in s["rows"].items():
            paper = f" (paper {row['paper_percent']} %)" if row.get("paper_percent") is not None and key == "stc" else ""
            rows.append((f"STC V_alpha={s['V_alpha']:g} {name}",
                         f"{row['violation_percent']:.1f} % violated{paper}, dynamics x{_fmt(row['dynamics_ratio_to_alone'])}"))
    for key in ("stc_warm_start", "stc_warm_start_stress"):
        w = r[key]
        for kind, row in w["summary"].items():
            rows.append((f"STC V_alpha={w['V_alpha']:g} SCvx from {kind}",
                         f"{row['converged']}/{row['n']} converged, median iterations {_fmt(row['iterations_median'])}, "
                         f"paired {_fmt(w['paired_iterations_median'].get(kind))}"))
    for row in r["bound"]["rows"]:
        rows.append((f"bound T={row['T']}", _fmt(row["bound"])))
    for k, v in r["drag"]["relative_change"].items():
        rows.append((f"drag: {k}", f"{100 * v:+.1f} %"))
    for k, v in r["targets"].items():
        rows.append((f"target {k}", f"{'met' if v['met'] else 'MISSED'} ({_fmt(v['value'])})"))
    return _table(rows)


def cmd_evaluate_samples(args: argparse.Namespace) -> int:
    from .diffusion import TrajDiffuser
    from .evaluate import evaluate_samples

    _check_new_outputs(args.overwrite, folder=args.out)
    model = TrajDiffuser.load(args.model)
    compose, sampling = _compose_from_args(args)
    try:
        report = evaluate_samples(model, args.data, args.out, n_problems=args.problems,
                                  samples_per_problem=args.samples, steps=args.steps, sampler=args.sampler,
                                  project=args.project, seed=args.seed, progress=_Progress("evaluate"),
                                  compose=compose, sampling=sampling, guidance=args.guidance,
                                  spacing=args.spacing, guidance_below=args.guidance_below)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    report.pop("model", None)
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def _add_report(sub, fmt) -> None:
    p = sub.add_parser("report", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="regenerate every figure and table into one HTML page",
                       description="Held-out problems, cold vs warm-started solves, sample quality, degree of "
                                   "optimality (the paper's Table 4) and runtime (its Figure 10), with "
                                   "the paper's numbers alongside: DIR/report.html, DIR/report.json and PNGs.")
    p.add_argument("--out", type=_nonempty, metavar="DIR", required=True, help="output folder")
    p.add_argument("--budget", choices=("small", "full"), default="small",
                   help="small: minutes (CI); full: the published one (default small)")
    p.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    _add_overwrite_arg(p, "the report in DIR")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from .diffusion import TrajDiffuser
    from .evaluate.report import make_report

    _check_new_outputs(args.overwrite, folder=args.out)
    model = TrajDiffuser.load(args.model)

    def progress(done: int, total: int, label: str) -> None:
        print(f"report: {done}/{total} {label} done", file=sys.stderr, flush=True)

    results = make_report(args.out, args.budget, model, progress)
    print(f"wrote {Path(args.out) / 'report.html'} ({results['wall_s']:.0f} s)")
    return EXIT_OK


# ---------------------------------------------------------------------------------------
# trajdiffuser bench
# ---------------------------------------------------------------------------------------

def _add_bench(sub, fmt) -> None:
    p = sub.add_parser("bench", formatter_class=fmt, help="benchmarks (see docs/benchmarks.md)",
                       description="Benchmarks that anyone can rerun; docs/benchmarks.md reports their output.")
    kinds = p.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    s = kinds.add_parser("solve", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="cold-start SCvx over sampled problems",
                         description="Cold-start SCvx over problems 0..N-1 of root seed SEED: convergence "
                                     "rate, iterations, wall time and its split. Progress goes to stderr.")
    _add_sample_args(s, n_default=50)
    s.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    s.set_defaults(func=cmd_bench_solve)
    c = kinds.add_parser("solvers", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="the same problems with Clarabel, ECOS and QOCO: t_f agreement",
                         description="Cold-start SCvx on problems 0..N-1 of SEED with each conic solver; "
                                     "reports the largest t_f difference to Clarabel and each solver's time.")
    _add_sample_args(c, n_default=10)
    c.set_defaults(func=cmd_bench_solvers)
    g = kinds.add_parser("generate", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="dataset generation rate with 1 and 2 workers",
                         description="Generate problems 0..N-1 of SEED into temporary stores with 1 and then 2 "
                                     "local workers; converged trajectories per second of each, end to end.")
    _add_sample_args(g, n_default=200)
    g.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    _add_warm_start_arg(g, "also measure generation warm-started by TrajDiffuser (the shipped model, or MODEL_DIR)")
    g.set_defaults(func=cmd_bench_generate)
    w = kinds.add_parser("warmstart", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                         help="cold SCvx vs land (TrajDiffuser warm start) on held-out problems",
                         description="Problems 0..N-1 of SEED (refused if SEED is the model's training seed): "
                                     "convergence rate (T/W >= 1), median iterations and wall time (sampling "
                                     "included) of cold starts and of `land`.")
    _add_sample_args(w, n_default=50, seed_default=2)  # the shipped model is trained on seed 1
    w.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    w.add_argument("--samples", type=_positive_int, help="warm starts drawn per problem (default: land's)")
    w.add_argument("--stc-aoa", action="store_true", help="every problem carries the angle-of-attack STC (V_alpha 2, 10 deg)")
    w.add_argument("--compose", metavar="SPEC", help="also land each problem with this composition (land --compose)")
    w.set_defaults(func=cmd_bench_warmstart)
    sm = kinds.add_parser("sample", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                          help="TrajDiffuser sampling time: 1 and 100 samples (the default DDIM), 100 (DDPM 1000)",
                          description="Median wall time of conditioned sampling on the demo problem.")
    sm.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    sm.add_argument("--no-ddpm", action="store_true", help="skip the 1000-step DDPM run")
    _add_guidance_below_arg(sm, "the DDIM is guided")
    sm.add_argument("--json", action="store_true", help="print one JSON object")
    sm.set_defaults(func=cmd_bench_sample)
    co = kinds.add_parser("compose", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                          help="composition at the user's defaults: STC violation of product / negation samples",
                          description="N unconditional samples alone, as `sample --compose product:stc_aoa` and "
                                      "`negation:stc_aoa` draw them (reverse DDIM, and annealed MALA): the percentage "
                                      "of nodes violating the angle-of-attack STC and the dynamics violation beside "
                                      "the model's own samples'.")
    _add_sample_args(co, n_default=50, seed_default=20261222)
    co.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    co.set_defaults(func=cmd_bench_compose)
    mi = kinds.add_parser("mission", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                          help="glide slope, tilt and rate limits on sampled problems: convergence, t_f, warm vs cold",
                          description="Problems 0..N-1 of SEED with the mission constraints added: the paper's problem "
                                      "cold, the mission problem cold and through land; convergence, t_f growth, "
                                      "iterations, how often each constraint binds, the check's largest violation.")
    _add_sample_args(mi, n_default=30, seed_default=20261217)
    mi.add_argument("--glideslope", type=float, default=10.0, metavar="DEG", help="glide slope (default 10 deg)")
    mi.add_argument("--tilt", type=float, default=75.0, metavar="DEG", help="tilt limit (default 75 deg)")
    mi.add_argument("--rate", type=float, default=90.0, metavar="DEG", help="rate limit (default 90 deg per unit time)")
    mi.add_argument("--model", type=_nonempty, metavar="MODEL_DIR", help="model directory (default: the shipped model)")
    mi.set_defaults(func=cmd_bench_mission)
    ld = kinds.add_parser("load", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                          help="the same work idle and beside busy processes: land, solve, sample, generate, train",
                          description="Runs land in-process on 8 problems of SEED and solve, sample, generate and "
                                      "train as whole processes (user defaults), first on an idle machine, then "
                                      "with BUSY spinning processes beside them; reports loaded / idle ratios "
                                      "(target <= 4x; land: the slowest loaded landing against the idle median).")
    ld.add_argument("--seed", type=_nonneg_int, default=20261216, help="root seed of the problems (default 20261216)")
    ld.add_argument("--busy", type=_nonneg_int, default=2, help="spinning processes beside the work (default 2)")
    ld.add_argument("--json", action="store_true", help="print one JSON object")
    ld.set_defaults(func=cmd_bench_load)
    st = kinds.add_parser("startup", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                          help="solve and land as whole processes: what a user waits for",
                          description="`trajdiffuser solve P.json` and `trajdiffuser land P.json` as new processes "
                                      "(start-up, imports and the work), REPEATS times each on the first feasible "
                                      "problem of SEED; median and max wall (targets: solve <= 1.2 s, land <= 3.5 s).")
    st.add_argument("--seed", type=_nonneg_int, default=20261216, help="root seed of the problem (default 20261216)")
    st.add_argument("--repeats", type=_positive_int, default=5, help="runs of each (default 5)")
    st.add_argument("--json", action="store_true", help="print one JSON object")
    st.set_defaults(func=cmd_bench_startup)


def _add_sample_args(p: argparse.ArgumentParser, n_default: int, seed_default: int = 0) -> None:
    """--n, --seed and --json, shared by the benchmarks over sampled problems."""
    p.add_argument("--n", type=_positive_int, default=n_default, help=f"number of problems (default {n_default})")
    p.add_argument("--seed", type=_seed, default=seed_default, help=f"root seed (default {seed_default})")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")


def cmd_bench_solvers(args: argparse.Namespace) -> int:
    from .bench import bench_solvers

    report = bench_solvers(n=args.n, seed=args.seed)
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def cmd_bench_solve(args: argparse.Namespace) -> int:
    from .bench import bench_solve

    report = bench_solve(n=args.n, seed=args.seed, solver=args.solver, progress=_Progress("bench solve"))
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def cmd_bench_generate(args: argparse.Namespace) -> int:
    from .bench import bench_generate
    from .progress import CountsProgress

    report = bench_generate(n=args.n, seed=args.seed, solver=args.solver, progress_factory=CountsProgress,
                            warm_start=args.warm_start)
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def cmd_bench_warmstart(args: argparse.Namespace) -> int:
    from .bench import bench_warmstart
    from .diffusion import TrajDiffuser

    from .compose import parse_spec

    report = bench_warmstart(n=args.n, seed=args.seed, model=TrajDiffuser.load(args.model), samples=args.samples,
                             progress=_Progress("bench warmstart"), stc_aoa=args.stc_aoa,
                             compose=parse_spec(args.compose) if args.compose else None)
    _print_report(report, args.json)
    return EXIT_OK


def _print_report(report: dict, as_json: bool) -> None:
    """One JSON object, or the table without the per-problem rows."""
    if as_json:
        print(_dumps(report))
    else:
        print(_table(list(_flatten({k: v for k, v in report.items() if k != "rows"}))))


def cmd_bench_sample(args: argparse.Namespace) -> int:
    from .bench import bench_sample
    from .diffusion import TrajDiffuser

    report = bench_sample(TrajDiffuser.load(args.model), ddpm=not args.no_ddpm, guidance_below=args.guidance_below)
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def cmd_bench_compose(args: argparse.Namespace) -> int:
    from .bench import bench_compose
    from .diffusion import TrajDiffuser

    _print_report(bench_compose(n=args.n, seed=args.seed, model=TrajDiffuser.load(args.model)), args.json)
    return EXIT_OK


def cmd_bench_mission(args: argparse.Namespace) -> int:
    from .bench import bench_mission
    from .diffusion import TrajDiffuser

    report = bench_mission(n=args.n, seed=args.seed, glideslope_deg=args.glideslope, tilt_max_deg=args.tilt,
                           omega_max_deg=args.rate, model=TrajDiffuser.load(args.model),
                           progress=_Progress("bench mission"))
    _print_report(report, args.json)
    return EXIT_OK


def cmd_bench_startup(args: argparse.Namespace) -> int:
    from .bench import bench_startup

    report = bench_startup(seed=args.seed, repeats=args.repeats)
    print(_dumps(report) if args.json else _table(list(_flatten(report))))
    return EXIT_OK


def cmd_bench_load(args: argparse.Namespace) -> int:
    from .bench import bench_load

    report = bench_load(seed=args.seed, busy=args.busy,
                        progress=lambda phase: print(f"bench load: {phase} done", file=sys.stderr, flush=True))
    if args.json:
        print(_dumps(report))
    else:
        for phase in ("idle", "loaded"):
            report[phase]["land_s"] = f"max {max(report[phase]['land_s']):.3f}, median {np.median(report[phase]['land_s']):.3f}"
        print(_table(list(_flatten(report))))
    return EXIT_OK


class _Progress:
    """progress(done, total, result) callback: one updating stderr line with rate and ETA."""

    def __init__(self, label: str) -> None:
        self.label, self.t0 = label, time.perf_counter()
        self.live = sys.stderr.isatty()

    def __call__(self, done: int, total: int, result: Any = None) -> None:
        elapsed = time.perf_counter() - self.t0
        rate = done / elapsed if elapsed > 0 else math.inf
        eta = (total - done) / rate if rate > 0 else math.inf
        line = f"{self.label}: {done}/{total}  {rate:.2f}/s  ETA {eta:.0f} s"
        if self.live:
            print("\r" + line, end="\n" if done == total else "", file=sys.stderr, flush=True)
        elif done == total or done % max(total // 10, 1) == 0:
            print(line, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------
# output helpers
# ---------------------------------------------------------------------------------------

def _table(rows: list[tuple[str, str]]) -> str:
    width = max((len(k) for k, _ in rows), default=0)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _flatten(d: dict, prefix: str = ""):
    """(dotted key, text) rows of a nested dict, for the human-readable tables."""
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            yield from _flatten(value, name + ".")
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            yield name, f"{len(value)}"
            for i, item in enumerate(value):
                yield f"  [{i}]", ", ".join(f"{k}={_fmt(v)}" for k, v in item.items())
        else:
            yield name, _fmt(value)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if value is None:
        return "-"
    return str(value)


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value
    return parse


_positive_int, _nonneg_int = _int_at_least(1), _int_at_least(0)
MAX_SEED = 2**63 - 1  # what torch's and numpy's generators take


def _int_in(low: int, high: int):
    def parse(text: str) -> int:
        value = _int_at_least(low)(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {value}")
        return value
    return parse


_seed = _int_in(0, MAX_SEED)


def _nonempty(text: str) -> str:
    """A path argument: an empty one would silently mean the current folder."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return text


def _positive_float(text: str) -> float:
    value = _nonneg_float(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be a finite number > 0, got 0")
    return value


def _open_fraction(text: str) -> float:
    value = _nonneg_float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text[:40]!r}")
    return value


def _nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {value}")
    return value


if __name__ == "__main__":
    sys.exit(main())
