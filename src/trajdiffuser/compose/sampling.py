"""Sample a composed energy: the samplers of mcmc.py, seeded, in physical units.

    comp = build(parse_spec("negation:stc_aoa"), model, problem=None, n=50)
    out = sample_composed(model, comp.energy, None, 50, SamplerSettings("mala"), seed=0)
    out.z, out.t_f, out.stats["mean_accept"]

Which sampler and how many steps: sampling_plan.resolve_plan (SamplerSettings is the request,
SamplingPlan the resolved plan; both live there, with every default).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from ..diffusion.model import (SAMPLE_CHUNK, SampleResult, check_problem_shape, check_projectable, check_sample_count)
from ..diffusion.representation import N_CHANNELS
from ..errors import UserError
from ..problem import Problem
from ..sampling_plan import STEP_SCALES, SamplerSettings, SamplingPlan, facts_of, resolve_plan, timesteps
from ..threads import limited
from .energy import Energy
from .mcmc import ENERGY_SAMPLERS

__all__ = ["STEP_SCALES", "SamplerSettings", "SamplingPlan", "draw", "sample_composed"]


def sample_composed(model, energy: Energy, problem: Problem | None, n: int,
                    settings: SamplerSettings | SamplingPlan = SamplerSettings(), seed: int = 0) -> SampleResult:
    """n samples of `energy` (built for this problem or unconditional), in physical units, by
    `settings` (a SamplerSettings, or a plan already resolved). Boundary conditions are
    inpainted as in TrajDiffuser.sample; deterministic for a seed."""
    if n < 1:
        raise UserError(f"n must be >= 1, got {n}")
    plan = settings if isinstance(settings, SamplingPlan) else resolve_plan(model, sampling=settings,
                                                                             conditioned=problem is not None)
    if not plan.composed:
        raise UserError(f"sampler '{plan.sampler}' is the model's own, not an energy's: use model.sample or draw")
    t0 = time.perf_counter()
    generator = torch.Generator().manual_seed(int(seed))
    x = torch.randn((n, N_CHANNELS, model.K), generator=generator)
    common = dict(generator=generator, inpaint=model.inpainter(problem, n), clip_x0=model.scaler.clip_x0(),
                  held=model.held_row)
    stats: dict = {}
    if plan.sampler == "reverse":
        options = dict(method=plan.method)
    else:
        options = dict(mcmc_steps=plan.mcmc_steps, step_size=plan.step_size, step_scale=plan.step_scale, stats=stats)
        if plan.sampler == "hmc":
            options["leapfrog"] = plan.leapfrog
    x = ENERGY_SAMPLERS[plan.sampler](energy, x, model.schedule, timesteps(model.schedule, plan), **common, **options)
    z, t_f = model.scaler.decode(x, problem)
    return SampleResult(z, t_f, time.perf_counter() - t0, plan.sampler, plan.steps, problem is not None,
                        _json_stats(stats), plan.guidance, plan.spacing, plan.guidance_below)


@limited()
def draw(model, problem: Problem | None, n: int, seed: int = 0, steps: int | None = None, sampler: str | None = None,
         compose: dict | None = None, sampling: SamplerSettings | None = None, project: int = 0,
         plan: SamplingPlan | None = None, guidance: float | None = None,
         spacing: float | None = None, guidance_below: int | None = None) -> SampleResult:
    """n samples for `problem` (None: unconditional): the model's own sampler (ddim | ddpm |
    distilled, `steps`), or, with a composition spec, an energy sampler (reverse | ula | mala |
    hmc; none named: sampling_plan.COMPOSED_SAMPLER) or MCMC settings, the composed energy (the model's alone without a spec); `plan`, a
    resolved SamplingPlan, in place of sampler, steps and sampling (resolve_plan decides
    otherwise). `project` Gauss-Newton steps onto the dynamics afterwards (TrajDiffuser.project).
    `guidance`: of the model's own ddim / ddpm (None: sampling_plan.GUIDANCE), at the levels t
    <= guidance_below (None: sampling_plan.GUIDANCE_BELOW); `spacing`: of the model's own ddim
    steps (None: sampling_plan.DDIM_SPACING)."""
    plan = plan or resolve_plan(model, sampler, steps, compose=compose, sampling=sampling, guidance=guidance,
                                spacing=spacing, conditioned=problem is not None, guidance_below=guidance_below)
    if not plan.composed:
        below, T = plan.guidance_below, facts_of(model).T
        if plan.guidance and below is None and T is not None:  # a plan made without the schedule's T: every level
            below = T - 1
        return model.sample(problem, n=n, steps=plan.steps, sampler=plan.sampler, seed=seed, project=project,
                            guidance=plan.guidance, spacing=plan.spacing, guidance_below=below)
    from .spec import build

    check_projectable(problem, project)
    check_sample_count(n)
    check_problem_shape(model, problem)
    # in batches of SAMPLE_CHUNK (bounded memory); batch b draws with seed + b, so a call of
    # <= SAMPLE_CHUNK samples is one batch with `seed` itself
    parts = []
    for b, start in enumerate(range(0, n, SAMPLE_CHUNK)):
        size = min(SAMPLE_CHUNK, n - start)
        energy = build(compose or {"energy": "model"}, model, problem, size, guidance=plan.guidance).energy
        parts.append(sample_composed(model, energy, problem, size, plan, seed=seed + b))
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
