"""Sample a composed energy: the samplers of mcmc.py, seeded, in physical units.

    comp = build(parse_spec("negation:stc_aoa"), model, problem=None, n=50)
    out = sample_composed(model, comp.energy, None, 50, SamplerSettings("mala"), seed=0)
    out.z, out.t_f, out.stats["mean_accept"]
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..diffusion.model import (SAMPLE_CHUNK, SAMPLER_STEPS, SampleResult, check_problem_shape, check_projectable, check_sample_count,
                               impose_boundary)
from ..diffusion.representation import N_CHANNELS
from ..errors import UserError
from ..problem import Problem
from ..threads import limited
from .energy import Energy
from .mcmc import SAMPLERS

STEP_SCALES = ("beta", "sigma2", "constant")
MCMC_LEVELS = 50  # annealed MCMC: noise levels when --steps is not given


@dataclass(frozen=True)
class SamplerSettings:
    """How to sample a composed energy (`--sampler` and its options on the CLI)."""

    sampler: str = "reverse"  # reverse | ula | mala | hmc
    steps: int | None = None  # reverse levels: the method's default (model.SAMPLER_STEPS), MCMC 50
    method: str = "ddim"  # reverse only: ddim | ddpm
    mcmc_steps: int = 4  # MCMC steps at every intermediate level
    step_size: float = 0.05  # h_t = step_size * step-scale base at level t (mcmc.mcmc_step_sizes)
    step_scale: str = "sigma2"  # beta | sigma2 | constant
    leapfrog: int = 3  # HMC leapfrog steps per move

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise UserError(f"--sampler '{self.sampler}' is not known (allowed: {', '.join(SAMPLERS)})")
        if self.method not in ("ddim", "ddpm"):
            raise UserError(f"reverse method must be ddim or ddpm, got {self.method!r}")
        if self.steps is not None and not 1 <= self.steps <= 1000:
            raise UserError(f"--steps must be in [1, 1000], got {self.steps}")
        if self.mcmc_steps < 0:
            raise UserError(f"--mcmc-steps must be >= 0, got {self.mcmc_steps}")
        if not self.step_size > 0:
            raise UserError(f"--step-size must be > 0, got {self.step_size}")
        if self.step_scale not in STEP_SCALES:
            raise UserError(f"--step-scale must be one of {', '.join(STEP_SCALES)}, got {self.step_scale!r}")
        if self.leapfrog < 1:
            raise UserError(f"--leapfrog must be >= 1, got {self.leapfrog}")

    def resolved_steps(self) -> int:
        if self.steps is not None:
            return self.steps
        if self.sampler == "reverse":
            return SAMPLER_STEPS[self.method]
        return MCMC_LEVELS

    def to_dict(self) -> dict:
        return {**self.__dict__, "steps": self.resolved_steps()}


def sample_composed(model, energy: Energy, problem: Problem | None, n: int,
                    settings: SamplerSettings = SamplerSettings(), seed: int = 0) -> SampleResult:
    """n samples of `energy` (built for this problem or unconditional), in physical units.
    Boundary conditions are inpainted as in TrajDiffuser.sample; deterministic for a seed."""
    if n < 1:
        raise UserError(f"n must be >= 1, got {n}")
    t0 = time.perf_counter()
    generator = torch.Generator().manual_seed(int(seed))
    x = torch.randn((n, N_CHANNELS, model.K), generator=generator)
    steps = settings.resolved_steps()
    common = dict(generator=generator, inpaint=model.inpainter(problem, n), clip_x0=model.scaler.clip_x0())
    stats: dict = {}
    if settings.sampler == "reverse":
        x = SAMPLERS["reverse"](energy, x, model.schedule, steps=steps, method=settings.method, **common)
    else:
        extra = {"leapfrog": settings.leapfrog} if settings.sampler == "hmc" else {}
        x = SAMPLERS[settings.sampler](energy, x, model.schedule, steps=steps, mcmc_steps=settings.mcmc_steps,
                                       step_size=settings.step_size, step_scale=settings.step_scale,
                                       stats=stats, **common, **extra)
    z, t_f = model.scaler.decode(x)
    if problem is not None:
        impose_boundary(z, problem)
    return SampleResult(z, t_f, time.perf_counter() - t0, settings.sampler, steps, problem is not None,
                          _json_stats(stats))


@limited()
def draw(model, problem: Problem | None, n: int, seed: int = 0, steps: int | None = None, sampler: str = "ddim",
         compose: dict | None = None, sampling: SamplerSettings | None = None, project: int = 0) -> SampleResult:
    """n samples for `problem` (None: unconditional): the model's own sampler (ddim | ddpm |
    distilled, `steps`), or, with a composition spec or MCMC settings, the composed energy;
    `project` Gauss-Newton steps onto the dynamics afterwards (TrajDiffuser.project)."""
    if compose is None and sampling is None:
        return model.sample(problem, n=n, steps=steps, sampler=sampler, seed=seed, project=project)
    from .spec import build

    check_projectable(problem, project)
    check_sample_count(n)
    check_problem_shape(model, problem)
    sampling = sampling or SamplerSettings(steps=steps)
    # in batches of SAMPLE_CHUNK (bounded memory); batch b draws with seed + b, so a call of
    # <= SAMPLE_CHUNK samples is one batch with `seed` itself
    parts = []
    for b, start in enumerate(range(0, n, SAMPLE_CHUNK)):
        size = min(SAMPLE_CHUNK, n - start)
        energy = build(compose or {"energy": "model"}, model, problem, size).energy
        parts.append(sample_composed(model, energy, problem, size, sampling, seed=seed + b))
    result = parts[0] if len(parts) == 1 else dataclasses.replace(
        parts[0], z=np.concatenate([p.z for p in parts]), t_f=np.concatenate([p.t_f for p in parts]),
        wall_s=sum(p.wall_s for p in parts))
    if project:
        t0 = time.perf_counter()
        result.stats["projection_defects"] = model.project(problem, result.z, result.t_f, project)
        result.wall_s += time.perf_counter() - t0
    return result


def _json_stats(stats: dict) -> dict:
    out = {}
    for k, v in stats.items():
        out[k] = v.tolist() if isinstance(v, torch.Tensor) else v
    return out
