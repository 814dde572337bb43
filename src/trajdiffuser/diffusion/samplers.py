"""Reverse-diffusion samplers. Each is one function with the same signature:

    sampler(eps_fn, x, schedule, steps, generator, inpaint=None, callback=None, clip_x0=None) -> x_0

eps_fn(x, t) returns the predicted noise for a batch at 0-based step indices t (a tensor of
shape (N,)); `x` is the starting noise x_T; `inpaint(x)` resets the known entries (boundary
conditions) and is applied to the start and after every step; `generator` (torch.Generator)
makes the run deterministic; `clip_x0` clamps each step's prediction of x_0 (the scaler's
data bounds): both samplers are written in terms of that prediction, so the clamp acts on
every step. Everything runs in the scaled image space.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..errors import UserError

from .schedule import NoiseSchedule

EpsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Inpaint = Callable[[torch.Tensor], torch.Tensor]
Clip = Callable[[torch.Tensor], torch.Tensor]


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def predict_x0(x: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor, clip_x0: Clip | None) -> torch.Tensor:
    """x_0 = (x_t - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar), clamped by clip_x0."""
    x0 = (x - (1 - alpha_bar).sqrt() * eps) / alpha_bar.sqrt()
    return clip_x0(x0) if clip_x0 is not None else x0


def sample_ddpm(eps_fn: EpsFn, x: torch.Tensor, schedule: NoiseSchedule, steps: int | None = None,
                generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
                callback=None, clip_x0: Clip | None = None) -> torch.Tensor:
    """DDPM ancestral sampling (Ho et al. 2020) over all T steps; `steps` must be None or T.
    The posterior mean is taken in its x_0 form, mu = c0 x_0 + c1 x_t (equal to the eps form
    without clipping)."""
    if steps not in (None, schedule.T):
        raise UserError(f"DDPM runs all T = {schedule.T} steps; use DDIM for fewer (got steps={steps})")
    inpaint = inpaint or _identity
    x = inpaint(x)
    var = schedule.posterior_variance()
    for i in reversed(range(schedule.T)):
        t = torch.full((x.shape[0],), i, dtype=torch.long)
        ab, ab_prev = schedule.alpha_bar[i], schedule.alpha_bar_prev[i]
        x0 = predict_x0(x, eps_fn(x, t), ab, clip_x0)
        mean = (ab_prev.sqrt() * schedule.betas[i] * x0 + schedule.alphas[i].sqrt() * (1 - ab_prev) * x) / (1 - ab)
        noise = torch.randn(x.shape, generator=generator) if i > 0 else torch.zeros_like(x)
        x = inpaint(mean + var[i].sqrt() * noise)
        if callback is not None:
            callback(i, x)
    return x


def ddim_timesteps(T: int, steps: int) -> list[int]:
    """`steps` 0-based step indices, evenly spaced and leading (0, T/steps, ..., T - T/steps;
    Song et al.'s DDIM): the first step is at 950 of 1000, not 999, because the cosine
    schedule's last level (alpha_bar ~ 2e-9) would amplify the noise-prediction error of the
    first x_0 estimate ~2e4-fold. Returned from high to low."""
    if not 1 <= steps <= T:
        raise UserError(f"steps must be in [1, {T}], got {steps}")
    return sorted({round(i * T / steps) for i in range(steps)}, reverse=True)


def sample_ddim(eps_fn: EpsFn, x: torch.Tensor, schedule: NoiseSchedule, steps: int | None = 20,
                generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
                callback=None, clip_x0: Clip | None = None, eta: float = 0.0) -> torch.Tensor:
    """DDIM (Song et al. 2021) on a uniform sub-sequence of `steps` steps; eta = 0 is deterministic
    given x_T, eta = 1 is DDPM-like."""
    inpaint = inpaint or _identity
    x = inpaint(x)
    ts = ddim_timesteps(schedule.T, steps or 20)
    for j, i in enumerate(ts):
        t = torch.full((x.shape[0],), i, dtype=torch.long)
        ab = schedule.alpha_bar[i]
        ab_prev = schedule.alpha_bar[ts[j + 1]] if j + 1 < len(ts) else torch.tensor(1.0)
        x0 = predict_x0(x, eps_fn(x, t), ab, clip_x0)
        eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()  # consistent with the clamped x0
        sigma = eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp(min=0).sqrt()
        direction = (1 - ab_prev - sigma**2).clamp(min=0).sqrt() * eps
        noise = torch.randn(x.shape, generator=generator) if eta > 0 and j + 1 < len(ts) else 0.0
        x = inpaint(ab_prev.sqrt() * x0 + direction + sigma * noise)
        if callback is not None:
            callback(i, x)
    return x


SAMPLERS = {"ddpm": sample_ddpm, "ddim": sample_ddim}
