"""TrajDiffuser: a trained energy model with its scaler and schedule, and how to sample it.

    model = TrajDiffuser.load()                     # the shipped checkpoint (or a MODEL_DIR)
    z, t_f = model.sample(problem, n=16)            # physical units: (16, 17, K), (16,); DDIM
    z, t_f = model.sample(problem, n=16, steps=20, spacing=1)  # 20 evenly spaced steps
    z, t_f = model.sample(None, n=16)               # unconditional, as in the paper
    z, t_f = model.sample(problem, n=16, sampler="distilled")  # one network pass (distill.py)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..checks import is_int
from ..errors import UserError
from ..problem import Problem
from ..threads import limited
from .networks import EnergyModel, NetConfig
from .representation import N_CHANNELS, TF_ROW, TrajectoryScaler, condition_of
from ..sampling_plan import SamplingPlan, resolve_plan, timesteps
from .samplers import EPS_SAMPLERS, HeldRow
from .schedule import NoiseSchedule, cosine_schedule

PROJECT_T_F_WEIGHT = 0.1  # measured: t_f moves 10x less in the weighted norm, so samples keep their t_f (docs/journal.md)


@dataclass
class SampleResult:
    z: np.ndarray  # (n, 17, K) physical
    t_f: np.ndarray  # (n,)
    wall_s: float
    sampler: str
    steps: int
    conditional: bool
    stats: dict = field(default_factory=dict)  # composed MCMC sampling: accept rates per level and sample
    guidance: float = 0.0  # the classifier-free guidance weight the draw used (conditioned; of the model's term when composed)
    spacing: float = 1.0  # the power of its steps' spacing (sampling_plan.ddim_timesteps; 1 for ddpm and the student)
    guidance_below: int | None = None  # guided only at levels t <= this (SamplingPlan.guidance_below)


class TrajDiffuser:
    def __init__(self, net: EnergyModel, scaler: TrajectoryScaler, schedule: NoiseSchedule,
                 meta: dict | None = None, student=None) -> None:
        self.net = net.eval().use_schedule(schedule)  # the network's sigma_t is this schedule's
        self.scaler = scaler
        self.schedule = schedule
        self.meta = meta or {}
        self.student = student  # distill.DistilledSampler or None: the one-step "distilled" sampler
        self._warmed_up = False

    @property
    def K(self) -> int:
        return self.net.cfg.K

    @property
    def config(self) -> NetConfig:
        return self.net.cfg

    @property
    def held_row(self) -> HeldRow | None:
        """The row this model's samplers hold below a level (its t_f, NetConfig.t_f_held_below), or None."""
        below = self.net.cfg.t_f_held_below
        return HeldRow(TF_ROW, below) if below > 0 else None

    @classmethod
    def load(cls, model_dir: str | Path | None = None) -> "TrajDiffuser":
        from .checkpoint import load_model

        return load_model(model_dir)

    # --- energies and noise predictions (used by samplers and by compose/) --------------
    def eps_fn(self, cond: torch.Tensor, guidance: float = 0.0,
               guidance_below: int | None = None) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """The noise prediction eps(x, t) for a sampler; guided by `guidance` at the levels
        t <= guidance_below (None: every level), one network pass instead of two above it."""
        if guidance_below is None:
            return lambda x, t: self.net.eps(x, t, cond, guidance=guidance)
        return lambda x, t: self.net.eps(x, t, cond, guidance=guidance if int(t.max()) <= guidance_below else 0.0)

    def energy(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.net.energy(x, t, cond)

    def condition(self, problem: Problem | None, n: int, config: NetConfig | None = None,
                  boundary: bool = True, scaler: TrajectoryScaler | None = None) -> torch.Tensor:
        """The (n, config.n_cond) network input for `problem` (None: unconditional; `boundary`
        False: its vehicle limits only); `config` and `scaler`: of the network that reads it
        (default: the energy's; the student's may differ)."""
        config = config or self.config
        if problem is None:
            return torch.zeros(n, config.n_cond)
        return condition_of(scaler or self.scaler, [problem], config.cond_state, boundary).expand(n, -1)

    def inpainter(self, problem: Problem | None, n: int, scaler: TrajectoryScaler | None = None):
        """x -> x with the problem's boundary values and the entries the representation fixes
        (in `scaler`'s space, default the energy's); without a problem those entries only, or
        None where there are none."""
        scaler = scaler or self.scaler
        if problem is None:
            derived = torch.as_tensor(scaler.derived())  # zero in the scaled space too
            return (lambda x: torch.where(derived, torch.zeros((), dtype=x.dtype), x)) if derived.any() else None
        mask, values = scaler.boundary([problem])
        values = values.expand(n, -1, -1)
        return lambda x: torch.where(mask, values, x)

    # --- sampling -----------------------------------------------------------------------
    def warm_up(self, problem: Problem | None = None, n: int = 8) -> None:
        """Pay torch's first-call set-up (allocator, oneDNN kernels: ~0.05-0.07 s here) with a
        one-step sample of the batch size to come, once per model object, so that later
        timings are the sampling's own."""
        if not self._warmed_up:
            problem = problem if problem is not None and problem.K == self.K else None
            self.sample(problem, n=n, steps=1)
            if self.student is not None and problem is not None:
                self.sample(problem, n=n, sampler="distilled")
            self._warmed_up = True

    @limited()  # small network passes: one torch thread unless asked (threads.py)
    def sample(self, problem: Problem | None = None, n: int = 1, steps: int | None = None,
               sampler: str = "ddim", seed: int = 0, return_scaled: bool = False,
               project: int = 0, boundary: bool = True, guidance: float | None = None,
               spacing: float | None = None, guidance_below: int | None = None) -> SampleResult:
        """n samples for `problem` (boundary conditions inpainted, limits and initial state as
        condition) or, with problem None, unconditional ones. Deterministic for a given seed.
        `project` > 0: that many Gauss-Newton steps of each sample onto the nonlinear dynamics
        afterwards (projection.py; needs a problem), weighted by this model's scales. `boundary` False:
        the problem's vehicle limits condition the samples, but their initial and final states
        are drawn too (trajectories of that vehicle from anywhere). `sampler` and `steps` are
        resolved by sampling_plan.resolve_plan (steps None: the sampler's default; guidance None:
        GUIDANCE, classifier-free guidance of ddim / ddpm on a conditioned draw, at the levels
        t <= guidance_below, None: GUIDANCE_BELOW for a posed problem, every level for a
        vehicle-only draw; spacing None: DDIM_SPACING, the power of the
        ddim steps' spacing)."""
        if not boundary and (problem is None or project or sampler == "distilled"):
            raise UserError("boundary=False conditions on a problem's vehicle limits: it needs a problem, and "
                            "neither projection nor the distilled sampler (both need the boundary values)")
        check_projectable(problem, project)
        plan = self._plan(sampler, problem, steps, guidance, spacing, guidance_below, posed=boundary)
        check_sample_count(n)
        check_problem_shape(self, problem)
        steps = plan.steps
        t0 = time.perf_counter()
        generator = torch.Generator().manual_seed(int(seed))
        x = torch.randn((n, N_CHANNELS, self.K), generator=generator)
        # in chunks: memory stays bounded, and a call of <= SAMPLE_CHUNK samples is one batch
        x = torch.cat([self._reverse(chunk, problem, boundary, plan, generator) for chunk in x.split(SAMPLE_CHUNK)])
        scaler = self.scaler_of(plan)
        z, t_f = scaler.decode(x, problem if boundary else None)
        stats = {}
        if project:
            stats["projection_defects"] = self.project(problem, z, t_f, project, scaler)
        return SampleResult(z, t_f, time.perf_counter() - t0, sampler, steps, problem is not None, stats,
                            plan.guidance, plan.spacing, plan.guidance_below)

    def _reverse(self, x: torch.Tensor, problem: Problem | None, boundary: bool, plan: SamplingPlan,
                 generator: torch.Generator) -> torch.Tensor:
        """One batch of start noise -> scaled samples."""
        n = len(x)
        reader = self.student.cfg if plan.sampler == "distilled" else None  # whose condition input
        scaler = self.scaler_of(plan)
        cond = self.condition(problem, n, reader, boundary=boundary, scaler=scaler)
        inpaint = self.inpainter(problem if boundary else None, n, scaler)
        if plan.sampler == "distilled":
            return self.student.draw(x, cond, inpaint or (lambda v: v), scaler.clip_x0())
        eps = self.eps_fn(cond, plan.guidance, plan.guidance_below)
        return EPS_SAMPLERS[plan.sampler](eps, x, self.schedule, timesteps(self.schedule, plan),
                                          generator=generator, inpaint=inpaint, clip_x0=scaler.clip_x0(),
                                          held=self.held_row)

    def scaler_of(self, plan: SamplingPlan) -> TrajectoryScaler:
        """The scaled space `plan`'s sampler draws in: the student's own for the distilled one."""
        return self.student.scaler if plan.sampler == "distilled" else self.scaler

    def project(self, problem: Problem, z: np.ndarray, t_f: np.ndarray, iterations: int,
                scaler: TrajectoryScaler | None = None) -> list[list[float]]:
        """Project physical samples (N, 17, K), (N,) onto the dynamics in place (projection.py),
        each entry weighted by its scale in `scaler` (default: the energy's, where the samples
        were drawn); the defect history of each."""
        from ..projection import project_onto_dynamics

        scales = (scaler or self.scaler).scale
        # t_f is one value behind K image entries; PROJECT_T_F_WEIGHT < 1 makes it stiffer
        t_f_scale = PROJECT_T_F_WEIGHT * float(scales[-1, 0]) / np.sqrt(self.K)
        histories = []
        for i in range(len(z)):
            out = project_onto_dynamics(problem, z[i], float(t_f[i]), iterations, scales, t_f_scale)
            z[i], t_f[i] = out.z, out.t_f
            histories.append(out.defects)
        return histories

    def project_one(self, problem: Problem, z: np.ndarray, t_f: float, iterations: int) -> tuple[np.ndarray, float]:
        """One trajectory (17, K), t_f projected onto the dynamics (a copy; see project)."""
        zs, t_fs = z[None].copy(), np.array([t_f], dtype=float)
        self.project(problem, zs, t_fs, iterations)
        return zs[0], float(t_fs[0])

    def _plan(self, sampler: str, problem: Problem | None, steps: int | None, guidance: float | None = None,
              spacing: float | None = None, guidance_below: int | None = None, posed: bool = True) -> SamplingPlan:
        """The plan of this model's own sampler `sampler` (ddim | ddpm | distilled)."""
        if sampler not in EPS_SAMPLERS and sampler != "distilled":
            raise UserError(f"sampler '{sampler}' is not known (allowed: {', '.join([*EPS_SAMPLERS, 'distilled'])}; "
                            "reverse / ula / mala / hmc sample an energy: compose.draw)")
        plan = resolve_plan(self, sampler, steps, guidance=guidance, spacing=spacing, conditioned=problem is not None,
                            guidance_below=guidance_below, posed=posed)
        if plan.sampler == "distilled" and problem is None:
            raise UserError("sampler 'distilled' draws conditioned samples only (it was distilled for warm "
                             "starts); give a problem, or use ddim / ddpm")
        return plan


# Samples per batch: the energy's gradient keeps ~0.2 MB of activations per sample, so a batch of
# 1024 peaks near 0.5 GB (measured: 1000 samples 0.46 GB, 3000 0.88 GB in one batch).
SAMPLE_CHUNK = 1024
# Samples per call: 100,000 are ~0.3 GB of float64 output and ~5 CPU-minutes of the default DDIM.
MAX_SAMPLES = 100_000


def check_sample_count(n: int) -> None:
    if not is_int(n, 1, MAX_SAMPLES):
        raise UserError(f"number of samples must be an integer in [1, {MAX_SAMPLES}], got {str(n)[:40]}")


def check_problem_shape(model, problem: Problem | None, what: str = "") -> None:
    """Refuse a problem of another K than `model` draws (a model draws one shape only);
    `what`: what asked for the samples, to begin the message with."""
    if problem is not None and problem.K != model.K:
        raise UserError(f"{what + ': ' if what else ''}the model was trained with K = {model.K} nodes; "
                        f"the problem has K = {problem.K}")


def check_projectable(problem: Problem | None, project: int) -> None:
    """Refuse, before any sampling, a projection without a problem to project onto."""
    if project and problem is None:
        raise UserError("projecting samples onto the dynamics needs a problem (its boundary values and vehicle)")


def build(cfg: NetConfig, scaler: TrajectoryScaler, T: int = 1000) -> TrajDiffuser:
    schedule = cosine_schedule(T)
    return TrajDiffuser(EnergyModel(cfg, schedule), scaler, schedule)
