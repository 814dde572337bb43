"""The `trajdiffuser` command line: parses arguments, calls the library, prints.

Every subcommand is a thin wrapper around a library function (Problem.load, optimizer.solve,
demo.run_demo, bench.bench_solve ...). This is the only module that prints or exits.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import __version__
from .errors import UserError

PROG = "trajdiffuser"
EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USER_ERROR = 0, 1, 2
SOLVER_CHOICES = ("clarabel", "ecos", "qoco")

EXIT_CODES_EPILOG = """\
exit codes:
  0  success (for solve and demo: the solve converged and passed the nonlinear check)
  1  the solve ran but did not converge (status infeasible, max_iterations or solver_error)
  2  user error: bad arguments, unreadable or invalid problem / guess file, unwritable output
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


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog=PROG, formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
        description="6-DoF minimum-time powered-descent trajectories by successive convexification (SCvx).")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_problem(sub, fmt)
    _add_solve(sub, fmt)
    _add_demo(sub, fmt)
    _add_bench(sub, fmt)
    return parser


# ---------------------------------------------------------------------------------------
# trajdiffuser problem
# ---------------------------------------------------------------------------------------

def _add_problem(sub, fmt) -> None:
    p = sub.add_parser("problem", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="print a problem of the paper's sampling distribution as JSON",
                       description="Print problem INDEX of root seed SEED (the paper's Table 'sampled') as JSON.")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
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
    p.add_argument("problem", metavar="PROBLEM.json", help="problem file (see README: problem-file format)")
    p.add_argument("--init", metavar="GUESS.npz", help="warm start: an .npz with z (17 x K) and t_f")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    p.add_argument("--out", metavar="SOL.npz", help="write the solution (z, t_f, converged, iterations, status)")
    p.add_argument("--plot", metavar="FILE.png", help="write a figure of the trajectory")
    p.add_argument("--json", action="store_true", help="print one JSON object (the result summary) instead")
    p.set_defaults(func=cmd_solve)


def cmd_solve(args: argparse.Namespace) -> int:
    from .layout import Trajectory
    from .optimizer import Settings, solve

    problem = _load_problem(args.problem)
    guess = Trajectory.load_npz(args.init) if args.init else None
    settings = Settings(solver=args.solver)
    _check_writable(args.out, args.plot)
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


def _check_writable(*paths: str | None) -> None:
    """Fail before a solve, not after it, when an output's folder does not exist."""
    for p in paths:
        if p is not None and not Path(p).resolve().parent.is_dir():
            raise UserError(f"cannot write {p}: folder {Path(p).resolve().parent} does not exist")


def _write_outputs(result, problem, out: str | None, plot: str | None) -> list[Path]:
    from .artifacts import save_solution
    from .plotting import plot_trajectory

    if result.trajectory is None:
        for flag, path in (("--out", out), ("--plot", plot)):
            if path is not None:
                print(f"{PROG}: {result.status}, no trajectory: {flag} {path} not written", file=sys.stderr)
        return []
    written = []
    if out is not None:
        written.append(save_solution(result, out, problem))
    if plot is not None:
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
# trajdiffuser demo
# ---------------------------------------------------------------------------------------

def _add_demo(sub, fmt) -> None:
    p = sub.add_parser("demo", formatter_class=fmt, epilog=EXIT_CODES_EPILOG,
                       help="solve the built-in example problem and write its files",
                       description="Solve the built-in problem (trajdiffuser.demo.DEFAULT_PROBLEM) from a cold "
                                   "start; write DIR/problem.json, DIR/solution.npz, DIR/trajectory.png.")
    p.add_argument("--out", metavar="DIR", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="clarabel", help="conic solver (default clarabel)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import DEFAULT_PROBLEM, run_demo
    from .optimizer import Settings

    result, paths = run_demo(args.out, Settings(solver=args.solver))
    print(format_summary(result, DEFAULT_PROBLEM))
    for path in paths.values():
        print(f"wrote {path}")
    return EXIT_OK if result.converged else EXIT_NOT_CONVERGED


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


def _add_sample_args(p: argparse.ArgumentParser, n_default: int) -> None:
    """--n, --seed and --json, shared by the benchmarks over sampled problems."""
    p.add_argument("--n", type=_positive_int, default=n_default, help=f"number of problems (default {n_default})")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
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


def _dumps(obj: Any) -> str:
    """Strict JSON (NaN / inf become null), one object."""
    return json.dumps(_json_safe(obj), allow_nan=False)


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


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


if __name__ == "__main__":
    sys.exit(main())
