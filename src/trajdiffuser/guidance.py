"""The main job: land(problem) -> an optimal trajectory, warm-started by TrajDiffuser.

    sample N warm starts conditioned on the problem (boundary conditions inpainted)
      -> rank them by a cheap score in physical units (dynamics defect + constraint violation)
      -> warm-start SCvx from the best; if it does not converge, from the next best
      -> if none converges, fall back to a cold start, and say so.

Whatever path it takes, a returned `converged` solution passed the optimizer's nonlinear check.
A problem outside the training distribution still lands (through the fallback if need be);
the result says which fields were out of distribution.
"""

from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .checks import is_int
from .errors import UserError
from .jsonio import finite_or_none as _num
from .layout import Trajectory
from .optimizer import Settings, SolveResult, cold_start, prepare, solve
from .optimizer.check import node_violations
from .optimizer.discretize import node_defects
from .problem import PAPER_DISTRIBUTION, Distribution, Problem
from .sampling_plan import LAND_STEPS, SamplingPlan, resolve_plan
from .threads import limited

# Defaults, measured on held-out problems (docs/journal.md, docs/recipes/warmstart_variants.md).
# With the model's distilled one-step sampler (diffusion/distill.py) a draw is one forward pass:
# 8 samples cost ~0.005 s where 8 DDIM draws of 5 steps cost ~0.05 s, for about one more
# median iteration; two Gauss-Newton steps of the tried sample onto the dynamics
# (projection.py, a few ms) win that iteration back and shorten the tail. 16 samples rank
# no better than 8 once projected (seed 3: 10 against 9 median iterations).
# Without a distilled sampler: 8 samples x 5 DDIM steps need the iterations of 8 x 10 at half
# the sampling time; 3 steps cost an iteration, 4 samples three. Trying a second candidate
# before the cold fallback rescues most bad first picks. (The steps live with every other
# sampling default in sampling_plan.py.)
DEFAULT_SAMPLES, DEFAULT_TRIES, DEFAULT_PROJECT = 8, 2, 2
DEFAULT_LAND_STEPS = LAND_STEPS
# Each warm start is scored (a propagation, ~1 ms); past a few dozen the ranking gains nothing
# (16 rank no better than 8), so one sampling batch is the most a landing draws.
MAX_LAND_SAMPLES = 1024


@dataclass(frozen=True)
class LandSettings:
    samples: int = DEFAULT_SAMPLES  # warm starts drawn from the model
    tries: int = DEFAULT_TRIES  # best-ranked samples tried before the cold fallback
    # reverse steps or MCMC levels; None: land's default for the sampler (DDIM: DEFAULT_LAND_STEPS;
    # the distilled sampler has one, which `auto` takes whatever `steps` says)
    steps: int | None = None
    # auto: the model's distilled sampler if it has one (and nothing is composed), else ddim; or
    # ddim | ddpm | distilled, or reverse | ula | mala | hmc on the composed energy. See `sampling`
    sampler: str = "auto"
    seed: int = 0
    project: int = DEFAULT_PROJECT  # Gauss-Newton steps onto the dynamics for each tried sample
    solver: Settings = field(default_factory=Settings)
    compose: dict | None = None  # a composition spec (compose/spec.py): sample that energy instead
    sampling: Any = None  # sampling_plan.SamplerSettings for composed or MCMC sampling (it decides the sampler)

    def __post_init__(self) -> None:
        for name, value, high in (("samples", self.samples, MAX_LAND_SAMPLES), ("tries", self.tries, MAX_LAND_SAMPLES),
                                  ("project", self.project, 100)):
            low = 0 if name == "project" else 1
            if not is_int(value, low, high):
                raise UserError(f"land {name} must be an integer in [{low}, {high}], got {str(value)[:40]}")

    def plan(self, model) -> SamplingPlan:
        """How `model` draws these warm starts (sampling_plan.resolve_plan, land's defaults)."""
        return resolve_plan(model, self.sampler, self.steps, compose=self.compose, sampling=self.sampling,
                            for_land=True)

    def resolved(self, model) -> "LandSettings":
        """These settings with `sampler` and `steps` those of the plan (steps None: the distilled
        sampler's one pass)."""
        plan = self.plan(model)
        return replace(self, sampler=plan.sampler, steps=plan.schedule_steps)


@dataclass
class LandResult:
    result: SolveResult  # the solve that is returned (warm or, after fallback, cold)
    fallback: bool  # True: no warm start converged, this is the cold start
    sample_s: float  # model sampling time (with the projection of the tried samples, if any)
    solve_s: float  # all SCvx solves (warm tries and fallback)
    wall_s: float
    scores: list[float]  # ranking score of every sample (ascending order = tried order)
    tried: list[dict[str, Any]]  # one entry per warm-started solve
    in_distribution: bool
    out_of_distribution_fields: list[str]
    cold: SolveResult | None = None  # with compare=True: a cold solve of the same problem
    sampling: dict[str, Any] = field(default_factory=dict)  # how the warm starts were drawn
    startup_s: float = 0.0  # once per process, not in wall_s: model load, subproblem set-up, kernel load

    @property
    def converged(self) -> bool:
        return self.result.converged

    def summary(self) -> dict[str, Any]:
        r = self.result
        out = {"status": r.status, "converged": r.converged, "iterations": r.iterations,
               "iterations_total": sum(t["iterations"] for t in self.tried) + (r.iterations if self.fallback else 0),
               "t_f": _num(r.t_f), "m_final": _num(r.m_final), "sample_s": self.sample_s, "solve_s": self.solve_s,
               "wall_s": self.wall_s, "startup_s": self.startup_s, "fallback": self.fallback, "samples": len(self.scores),
               "tried": self.tried, "in_distribution": self.in_distribution,
               "out_of_distribution_fields": self.out_of_distribution_fields, "reason": r.reason,
               "check": r.check.to_dict() if r.check else None, "sampling": self.sampling}
        if self.cold is not None:
            c = self.cold
            out["cold"] = {"status": c.status, "converged": c.converged, "iterations": c.iterations,
                           "t_f": _num(c.t_f), "m_final": _num(c.m_final), "wall_s": c.wall_s}
        return out


@limited()  # one thread for the projection's banded solves and the network (threads.py)
def land(problem: Problem, model=None, settings: LandSettings = LandSettings(), compare: bool = False) -> LandResult:
    """Solve `problem`, warm-started from TrajDiffuser samples (model: a TrajDiffuser; None
    loads the shipped one)."""
    t0 = time.perf_counter()
    ood = out_of_distribution(problem)
    reason = problem.infeasibility_reason()
    if reason is not None:  # refused before sampling, as the optimizer would
        r = solve(problem, settings=settings.solver)
        return LandResult(r, False, 0.0, r.wall_s, time.perf_counter() - t0, [], [], not ood, ood)
    model = model if model is not None else _load_shipped_model()
    plan = settings.plan(model)
    if plan.composed:
        # a composition asked for is drawn or refused, not replaced by the cold start
        from .diffusion.model import check_problem_shape

        check_problem_shape(model, problem, "compose / sampling")
    _start_up(problem, model, settings)
    startup_s = time.perf_counter() - t0
    t0 = time.perf_counter()  # the landing's own clock starts after the once-per-process work
    if problem.K != model.K:  # the model cannot draw this shape: straight to the cold start
        r = solve(problem, settings=settings.solver)
        cold = solve(problem, settings=settings.solver) if compare else None
        return LandResult(r, True, 0.0, r.wall_s, time.perf_counter() - t0 - (cold.wall_s if cold else 0.0),
                          [], [], False, ood + ["K"], cold, startup_s=startup_s)
    sample = draw_warm_starts(problem, model, settings, plan)
    scores = np.array([warm_start_score(problem, z, t_f) for z, t_f in zip(sample.z, sample.t_f)])
    order = np.argsort(scores, kind="stable")
    tried, solve_s, project_total, result = [], 0.0, 0.0, None
    for i in order[: settings.tries]:
        if not math.isfinite(scores[i]):
            break
        guess, project_s = _warm_start(problem, model, sample.z[i], float(sample.t_f[i]), settings.project)
        r = solve(problem, warm_start=guess, settings=settings.solver)
        solve_s += r.wall_s
        project_total += project_s
        tried.append({"sample": int(i), "score": float(scores[i]), "status": r.status, "iterations": r.iterations,
                      "t_f": _num(r.t_f), "wall_s": r.wall_s, "project_s": project_s})
        if r.converged:
            result = r
            break
    fallback = result is None
    if fallback:
        result = solve(problem, settings=settings.solver)
        solve_s += result.wall_s
    cold = solve(problem, settings=settings.solver) if compare else None
    wall = time.perf_counter() - t0 - (cold.wall_s if cold is not None else 0.0)
    return LandResult(result, fallback, sample.wall_s + project_total, solve_s, wall, [float(scores[i]) for i in order], tried,
                      not ood, ood, cold, sampling_summary(settings, sample), startup_s)


def _warm_start(problem: Problem, model, z: np.ndarray, t_f: float, project: int) -> tuple[Trajectory, float]:
    """The sample as a warm start, first projected onto the dynamics if `project` > 0; and the
    time that took."""
    if not project:
        return Trajectory(z, t_f), 0.0
    t0 = time.perf_counter()
    z, t_f = model.project_one(problem, z, t_f, project)
    return Trajectory(z, t_f), time.perf_counter() - t0


def _load_shipped_model():
    from .diffusion import TrajDiffuser

    return TrajDiffuser.load()


def _start_up(problem: Problem, model, settings: LandSettings) -> None:
    """Pay the once-per-process costs: the subproblem set-up and kernel load
    (optimizer.prepare) and torch's first-call set-up (TrajDiffuser.warm_up). Each is a
    no-op the second time in a process."""
    prepare(problem, settings.solver)
    model.warm_up(problem, settings.samples)
    guess = cold_start(problem)  # loads the ranking's propagation kernel (~0.02 s the first time)
    warm_start_score(problem, guess.z, guess.t_f)
    for name in ("compose", "projection"):  # their first import (~0.02 s) is start-up too
        importlib.import_module(f"{__package__}.{name}")


def draw_warm_starts(problem: Problem, model, settings: LandSettings, plan: SamplingPlan | None = None):
    """settings.samples samples for `problem` by `plan` (None: settings.plan(model)): the model's
    own sampler, or, with a composition or an MCMC sampler, the composed energy (C-TrajDiffuser)."""
    from .compose import draw

    return draw(model, problem, settings.samples, seed=settings.seed, compose=settings.compose,
                plan=plan or settings.plan(model))


def sampling_summary(settings: LandSettings, sample) -> dict[str, Any]:
    """What drew the warm starts: sampler, steps, composition (one line), MCMC acceptance."""
    out = {"sampler": sample.sampler, "steps": sample.steps, "samples": settings.samples, "compose": None,
           "project": settings.project}
    if settings.compose is not None:
        from .compose import describe

        out["compose"] = describe(settings.compose)
    if sample.stats:
        out["mean_accept"] = sample.stats.get("mean_accept")
    return out


def warm_start_score(problem: Problem, z: np.ndarray, t_f: float) -> float:
    """Cheap ranking score, physical units: the summed absolute dynamics defect of the K-1
    intervals (one RK4 propagation each) plus the summed node constraint violations.
    inf for samples that cannot be propagated (t_f <= 0, non-finite entries)."""
    defect = float(np.abs(node_defects(z, t_f, problem)).sum())
    if math.isnan(defect):  # not propagated (node_defects is NaN where it cannot be)
        return math.inf
    violation = sum(node_violations(problem, z).values())
    return defect + violation


def out_of_distribution(problem: Problem, dist: Distribution = PAPER_DISTRIBUTION) -> list[str]:
    """Fields of `problem` outside the training distribution (the paper's Table sampled), plus
    any structural difference (another K, the STC option) from what the model was trained on."""
    r0, v0, w0 = problem.r0, problem.v0, problem.omega0
    checks = {
        "r0[up]": (r0[0], dist.r_up), "r0[2]": (r0[1], dist.r_lateral), "r0[3]": (r0[2], dist.r_lateral),
        "v0[up]": (v0[0], dist.v_up), "v0[2]": (v0[1], dist.v_lateral), "v0[3]": (v0[2], dist.v_lateral),
        "omega0[2]": (math.degrees(w0[1]), dist.omega_lateral_deg),
        "omega0[3]": (math.degrees(w0[2]), dist.omega_lateral_deg),
        "m_wet": (problem.m_wet, dist.m_wet), "m_dry": (problem.m_dry, dist.m_dry),
        "delta_max_deg": (problem.delta_max_deg, dist.delta_max_deg),
        "T_max": (problem.T_max, dist.T_max), "T_min": (problem.T_min, dist.T_min),
    }
    tol = 1e-9
    out = [name for name, (value, (lo, hi)) in checks.items() if not lo - tol <= value <= hi + tol]
    if abs(w0[0]) > tol:
        out.append("omega0[1]")
    tilt = math.degrees(2 * math.acos(min(abs(problem.q0[0]), 1.0)))
    if tilt > math.sqrt(2) * max(abs(a) for a in dist.tilt_deg) + 1e-6:  # both Euler angles at their limit
        out.append("q0")
    if problem.stc_aoa is not None:
        out.append("stc_aoa")
    out += list(problem.mission_constraints)  # the training problems have none: the samples ignore them
    if problem.v_f != Problem.__dataclass_fields__["v_f"].default:
        out.append("v_f")
    return out
