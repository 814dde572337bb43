"""Reverse-diffusion samplers of a noise prediction. Each is one function with the same signature
(after k-diffusion's k_diffusion/sampling.py, whose samplers take their sigmas from outside):

    sample_x(eps_fn, x, schedule, timesteps, *, generator=None, inpaint=None, clip_x0=None,
             callback=None, ...) -> x_0

eps_fn(x, t) returns the predicted noise for a batch at 0-based step indices t (a tensor of
shape (N,)); `x` is the starting noise x_T; `timesteps` the 0-based steps to visit, high to low,
chosen outside (sampling_plan.timesteps for a plan, sampling_plan.ddim_timesteps for a number);
`inpaint(x)` resets the known entries (boundary conditions) and is applied to the start and
after every step; `generator` (torch.Generator) makes the run deterministic; `clip_x0` clamps
each step's prediction of x_0 (the scaler's data bounds): both updates are written in terms of
that prediction, so the clamp acts on every step; `callback(i, x)` sees x after the step from
level i; `held` (a HeldRow, or None) a row that is drawn only down to a level and then held.
Everything runs in the scaled image space.

Each algorithm's update is one step function (ddim_step, ddpm_step); compose/mcmc.py's reverse
and annealed MCMC samplers use the same ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..errors import UserError
from ..sampling_plan import DDIM_ETA
from .schedule import NoiseSchedule

EpsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Inpaint = Callable[[torch.Tensor], torch.Tensor]
Clip = Callable[[torch.Tensor], torch.Tensor]


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def steps_of(x: torch.Tensor, i: int) -> torch.Tensor:
    """The step index i for every sample of x, (N,) long."""
    return torch.full((x.shape[0],), i, dtype=torch.long, device=x.device)


def randn_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)


def predict_x0(x: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor, clip_x0: Clip | None) -> torch.Tensor:
    """x_0 = (x_t - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar), clamped by clip_x0."""
    x0 = (x - (1 - alpha_bar).sqrt() * eps) / alpha_bar.sqrt()
    return clip_x0(x0) if clip_x0 is not None else x0


@dataclass(frozen=True)
class HeldRow:
    """A row of the image (one number, as t_f's row: its mean is what decodes) that is drawn
    down to level `below` and then held: a sampler keeps the row's x_0 estimate of each level
    >= below and, from the first x below it on, writes the last one there as a known entry.
    A model trained so (train --t-f-held-below) has seen that row clean at those levels; its
    low-noise steps then refine the rest for that value instead of moving it."""

    row: int
    below: int

    def estimate(self, x: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor,
                 clip_x0: Clip | None) -> torch.Tensor:
        """The row's x_0 estimate at x, (N, 1): its mean over the row."""
        return predict_x0(x, eps, alpha_bar, clip_x0)[:, self.row].mean(dim=-1, keepdim=True)

    def holds_at(self, level: int | None) -> bool:
        """Whether x at `level` (None: the data) has the row held."""
        return level is None or level < self.below

    def write(self, x: torch.Tensor, value: torch.Tensor | None, level: int | None) -> torch.Tensor:
        """x at `level` with the held value in the row where it holds there."""
        if value is None or not self.holds_at(level):
            return x
        x = x.clone()
        x[:, self.row] = value.to(x).expand_as(x[:, self.row])
        return x

    def free(self, free: torch.Tensor, level: int | None) -> torch.Tensor:
        """An MCMC kernel's free-entry mask at `level`, without the row where it holds."""
        if not self.holds_at(level):
            return free
        free = free.clone()
        free[:, self.row] = 0
        return free


def track_held(held: HeldRow | None, value: torch.Tensor | None, i: int, x: torch.Tensor, eps: torch.Tensor,
               schedule: NoiseSchedule, clip_x0: Clip | None) -> torch.Tensor | None:
    """The held row's value after the network's eps at level i: its estimate while i >= below,
    else the value held (None: nothing held)."""
    if held is None or held.holds_at(i):
        return value
    return held.estimate(x, eps, schedule.alpha_bar[i].to(x), clip_x0)


def ddim_step(x: torch.Tensor, eps: torch.Tensor, schedule: NoiseSchedule, i: int, i_next: int | None, *,
              eta: float = DDIM_ETA, generator: torch.Generator | None = None,
              clip_x0: Clip | None = None) -> torch.Tensor:
    """One DDIM step (Song et al. 2021) from level i to level i_next (None: to the data,
    alpha_bar = 1), given the noise prediction eps at x; eta = 0 is deterministic, eta = 1
    DDPM-like. A clamped x_0 is followed by the eps consistent with it."""
    ab = schedule.alpha_bar[i].to(x)
    ab_next = schedule.alpha_bar[i_next].to(x) if i_next is not None else torch.ones((), dtype=x.dtype, device=x.device)
    x0 = predict_x0(x, eps, ab, clip_x0)
    if clip_x0 is not None:
        eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
    sigma = eta * ((1 - ab_next) / (1 - ab) * (1 - ab / ab_next)).clamp(min=0).sqrt()
    out = ab_next.sqrt() * x0 + (1 - ab_next - sigma**2).clamp(min=0).sqrt() * eps
    if eta > 0 and i_next is not None:
        out = out + sigma * randn_like(x, generator)
    return out


def ddpm_step(x: torch.Tensor, eps: torch.Tensor, schedule: NoiseSchedule, i: int, *,
              generator: torch.Generator | None = None, clip_x0: Clip | None = None) -> torch.Tensor:
    """One DDPM ancestral step (Ho et al. 2020) from level i to level i - 1 (i = 0: to the data,
    no noise). The posterior mean is taken in its x_0 form, mu = c0 x_0 + c1 x_t (equal to the
    eps form without clipping)."""
    ab, ab_prev = schedule.alpha_bar[i], schedule.alpha_bar_prev[i]
    x0 = predict_x0(x, eps, ab, clip_x0)
    mean = (ab_prev.sqrt() * schedule.betas[i] * x0 + schedule.alphas[i].sqrt() * (1 - ab_prev) * x) / (1 - ab)
    if i == 0:
        return mean
    return mean + schedule.posterior_variance()[i].sqrt() * randn_like(x, generator)


def sample_ddpm(eps_fn: EpsFn, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
                generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
                clip_x0: Clip | None = None, callback=None, held: HeldRow | None = None) -> torch.Tensor:
    """DDPM ancestral sampling (Ho et al. 2020); `timesteps` must be all T steps, T - 1 to 0."""
    if list(timesteps) != list(range(schedule.T - 1, -1, -1)):
        raise UserError(f"DDPM runs all T = {schedule.T} steps; use DDIM for fewer (got steps={len(timesteps)})")
    inpaint = inpaint or _identity
    x = inpaint(x)
    value = None
    for i in timesteps:
        eps = eps_fn(x, steps_of(x, i))
        value = track_held(held, value, i, x, eps, schedule, clip_x0)
        x = inpaint(ddpm_step(x, eps, schedule, i, generator=generator, clip_x0=clip_x0))
        if held is not None:
            x = held.write(x, value, i - 1 if i > 0 else None)
        if callback is not None:
            callback(i, x)
    return x


def sample_ddim(eps_fn: EpsFn, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
                generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
                clip_x0: Clip | None = None, callback=None, eta: float = DDIM_ETA,
                held: HeldRow | None = None) -> torch.Tensor:
    """DDIM (Song et al. 2021) over `timesteps`; eta = 0 is deterministic given x_T, eta = 1 is DDPM-like."""
    inpaint = inpaint or _identity
    x = inpaint(x)
    value = None
    for j, i in enumerate(timesteps):
        i_next = timesteps[j + 1] if j + 1 < len(timesteps) else None
        eps = eps_fn(x, steps_of(x, i))
        value = track_held(held, value, i, x, eps, schedule, clip_x0)
        x = inpaint(ddim_step(x, eps, schedule, i, i_next, eta=eta, generator=generator, clip_x0=clip_x0))
        if held is not None:
            x = held.write(x, value, i_next)
        if callback is not None:
            callback(i, x)
    return x


EPS_SAMPLERS = {"ddim": sample_ddim, "ddpm": sample_ddpm}  # samplers of a noise prediction, by name
