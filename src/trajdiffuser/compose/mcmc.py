"""Samplers for composed energies: reverse diffusion, and annealed MCMC (Du et al. 2023,
"Reduce, Reuse, Recycle"). Every sampler is one function with the signature of
diffusion/samplers.py, with an Energy in place of eps_fn:

    sample_x(energy, x, schedule, timesteps, *, generator=None, inpaint=None, clip_x0=None,
             callback=None, **options) -> x_0

`timesteps` (the 0-based levels to visit, high to low) is chosen outside:
sampling_plan.timesteps(schedule, plan), or sampling_plan.ddim_timesteps(T, n). x may have any
shape (N, ...). `inpaint(x)` resets the known entries and is applied to the start, after every
reverse step and after every MCMC step; it must be a mask-style reset such as
TrajDiffuser.inpainter (the MCMC kernels find the entries it fixes by probing it once and move
only the others). All randomness is drawn from `generator`. The options' defaults are the
sampling plan's (sampling_plan.py: MCMC_STEPS, STEP_SIZE, STEP_SCALE, LEAPFROG, MCMC_ETA).

Scaling of the MCMC targets. With eps = grad_x E (compose/energy.py), level t has

    sigma_t = sqrt(1 - alpha_bar_t),   score  grad log p_t = -eps(x, t) / sigma_t,
    U_t(x) = -log p_t(x) + const = E(x, t) / sigma_t,

and U_t is the negative log density in MALA's and HMC's Metropolis tests. For a trained model
E is only known up to a constant per level, which cancels in the tests (same t on both sides).

Annealed MCMC (sample_ula / sample_mala / sample_hmc): a reverse step (diffusion/samplers.py's
ddim_step with `eta`; over all T levels with eta = 1 it is DDPM ancestral sampling) from level i
to the next level i', then `mcmc_steps` MCMC steps targeting p_{i'}; the last reverse step, to
the data, has no MCMC. Step size at level t, h_t (mcmc_step_sizes):
    "sigma2"   h_t = step_size * (1 - alpha_bar_t)   (the default)
    "beta"     h_t = step_size * beta_t   (the DDPM drift is a Langevin drift of step beta_t on
                                           p_t; Du et al. scale with beta_t too)
    "constant" h_t = step_size
    or a (T,) tensor of step sizes used as is.
ULA:  x' = x - h grad U + sqrt(2h) xi (no correction).
MALA: the ULA proposal, accepted per sample with prob min(1, exp(U(x) - U(x') + log q(x|x') - log q(x'|x))).
HMC:  unit mass, `leapfrog` leapfrog steps of size sqrt(2h) (one step equals MALA's proposal),
      accepted per sample on the Hamiltonian U + |p|^2 / 2.
Pass `stats={}` to receive, per MCMC level: "levels", "step_sizes", "accept_rate" (mean over
samples and steps), plus "accept_per_sample" (N,) and "mean_accept" over the whole run.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ..diffusion.samplers import EPS_SAMPLERS, HeldRow, ddim_step, randn_like, steps_of, track_held
from ..diffusion.schedule import NoiseSchedule
from ..sampling_plan import DDIM_ETA, LEAPFROG, MCMC_ETA, MCMC_STEPS, REVERSE_METHODS, STEP_SCALE, STEP_SIZE
from .energy import Energy

Inpaint = Callable[[torch.Tensor], torch.Tensor]
Clip = Callable[[torch.Tensor], torch.Tensor]  # the scaler's clamp of x0 predictions (optional)
Cache = tuple[torch.Tensor, torch.Tensor] | None  # (E, eps) at the current x


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def _per_sample(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(N,) -> (N, 1, ..., 1), to broadcast against x."""
    return v.view(-1, *([1] * (x.dim() - 1)))


def _sq(x: torch.Tensor) -> torch.Tensor:
    return x.pow(2).flatten(1).sum(dim=1)


def free_entries(inpaint: Inpaint | None, x: torch.Tensor) -> torch.Tensor:
    """1 where inpaint leaves x alone, 0 where it resets it (found by probing it at x and x + 1)."""
    if inpaint is None:
        return torch.ones_like(x)
    return (inpaint(x) != inpaint(x + 1.0)).to(x.dtype)


def mcmc_step_sizes(schedule: NoiseSchedule, step_size: float | torch.Tensor = STEP_SIZE,
                    scale: str = STEP_SCALE) -> torch.Tensor:
    """h_t for every level t (T,) (see the module docstring)."""
    if isinstance(step_size, torch.Tensor) and step_size.dim() == 1:
        if step_size.shape[0] != schedule.T:
            raise ValueError(f"step_size tensor must have T = {schedule.T} entries, got {step_size.shape[0]}")
        return step_size
    bases = {"beta": schedule.betas, "sigma2": 1 - schedule.alpha_bar, "constant": torch.ones(schedule.T)}
    if scale not in bases:
        raise ValueError(f"step scale must be one of {', '.join(bases)}, got {scale!r}")
    return float(step_size) * bases[scale]


# ---------------------------------------------------------------------------------------
# reverse diffusion on the composed eps (the paper's method)
# ---------------------------------------------------------------------------------------

def sample_reverse(energy: Energy, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
                   generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
                   clip_x0: Clip | None = None, callback=None, method: str = "ddim",
                   eta: float = DDIM_ETA, held: HeldRow | None = None) -> torch.Tensor:
    """Reverse diffusion (DDIM, or DDPM over all T steps) with eps = grad_x E of the composite."""
    if method not in REVERSE_METHODS:
        raise ValueError(f"method must be 'ddim' or 'ddpm', got {method!r}")
    extra = {"eta": eta} if method == "ddim" else {}
    return EPS_SAMPLERS[method](energy.eps, x, schedule, timesteps, generator=generator, inpaint=inpaint,
                                clip_x0=clip_x0, callback=callback, held=held, **extra)


# ---------------------------------------------------------------------------------------
# MCMC kernels on p_t ∝ exp(-E / sigma_t); each returns (x', accepted (N,) bool, cache at x')
# ---------------------------------------------------------------------------------------

def _u_and_grad(energy: Energy, x: torch.Tensor, t: torch.Tensor, sigma: torch.Tensor,
                cache: Cache) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """U = E / sigma (N,), grad U = eps / sigma, and the (E, eps) cache at x."""
    e, eps = cache if cache is not None else energy.energy_and_eps(x, t)
    return e / sigma, eps / _per_sample(sigma, eps), (e, eps)


def _metropolis(log_alpha: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Per-sample accept: log u < log alpha with its own u ~ U(0, 1) for each sample."""
    u = torch.rand(log_alpha.shape, generator=generator, dtype=log_alpha.dtype, device=log_alpha.device)
    return torch.isfinite(log_alpha) & (torch.log(u) < log_alpha)


def _select(accept: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    return torch.where(_per_sample(accept, new), new, old)


def _select_cache(accept: torch.Tensor, new: tuple, old: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    return _select(accept, new[0], old[0]), _select(accept, new[1], old[1])


def ula_step(energy: Energy, x: torch.Tensor, t: torch.Tensor, h: float, sigma: torch.Tensor,
             generator: torch.Generator | None, free: torch.Tensor, cache: Cache = None):
    """Unadjusted Langevin: x - h grad U + sqrt(2h) xi on the free entries; always 'accepted'."""
    _, grad, _ = _u_and_grad(energy, x, t, sigma, cache)
    x_new = x + free * (-h * grad + math.sqrt(2 * h) * randn_like(x, generator))
    return x_new, torch.ones(x.shape[0], dtype=torch.bool, device=x.device), None


def mala_step(energy: Energy, x: torch.Tensor, t: torch.Tensor, h: float, sigma: torch.Tensor,
              generator: torch.Generator | None, free: torch.Tensor, cache: Cache = None):
    """Metropolis-adjusted Langevin (Roberts & Tweedie 1996), accepted or rejected per sample.

    Proposal q(y | x) = N(x - h grad U(x), 2h I) on the free entries; the test uses U = E / sigma.
    """
    u, grad, cache = _u_and_grad(energy, x, t, sigma, cache)
    y = x + free * (-h * grad + math.sqrt(2 * h) * randn_like(x, generator))
    u_y, grad_y, cache_y = _u_and_grad(energy, y, t, sigma, None)
    log_q_fwd = -_sq(free * (y - x + h * grad)) / (4 * h)  # log q(y | x) + const
    log_q_bwd = -_sq(free * (x - y + h * grad_y)) / (4 * h)  # log q(x | y) + const
    accept = _metropolis(u - u_y + log_q_bwd - log_q_fwd, generator)
    return _select(accept, y, x), accept, _select_cache(accept, cache_y, cache)


def hmc_step(energy: Energy, x: torch.Tensor, t: torch.Tensor, h: float, sigma: torch.Tensor,
             generator: torch.Generator | None, free: torch.Tensor, cache: Cache = None, leapfrog: int = LEAPFROG):
    """Hamiltonian Monte Carlo (Duane et al. 1987; Neal 2011): unit mass, `leapfrog` steps of
    size sqrt(2h), accepted or rejected per sample on H = U + |p|^2 / 2."""
    if leapfrog < 1:
        raise ValueError(f"leapfrog must be >= 1, got {leapfrog}")
    step = math.sqrt(2 * h)
    u, grad, cache = _u_and_grad(energy, x, t, sigma, cache)
    p = free * randn_like(x, generator)
    h_start = u + 0.5 * _sq(p)
    y = x
    p = p - 0.5 * step * free * grad
    for k in range(leapfrog):
        y = y + step * p
        u_y, grad_y, cache_y = _u_and_grad(energy, y, t, sigma, None)
        p = p - (step if k < leapfrog - 1 else 0.5 * step) * free * grad_y
    accept = _metropolis(h_start - (u_y + 0.5 * _sq(p)), generator)
    return _select(accept, y, x), accept, _select_cache(accept, cache_y, cache)


KERNELS = {"ula": ula_step, "mala": mala_step, "hmc": hmc_step}


# ---------------------------------------------------------------------------------------
# annealed MCMC: reverse steps with MCMC at every intermediate level
# ---------------------------------------------------------------------------------------

def _annealed(kernel, energy: Energy, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
              generator: torch.Generator | None, inpaint: Inpaint | None, clip_x0: Clip | None, callback,
              mcmc_steps: int, step_size: float | torch.Tensor, step_scale: str, eta: float, stats: dict | None,
              held: HeldRow | None = None, **kernel_options) -> torch.Tensor:
    if mcmc_steps < 0:
        raise ValueError(f"mcmc_steps must be >= 0, got {mcmc_steps}")
    free = free_entries(inpaint, x)
    inpaint = inpaint or _identity
    x = inpaint(x)
    hs = mcmc_step_sizes(schedule, step_size, step_scale)
    levels, sizes, rates = [], [], []
    accepted_total = torch.zeros(x.shape[0], dtype=torch.float64, device=x.device)
    value = None  # the held row's value (samplers.HeldRow)
    for j, i in enumerate(timesteps):
        i_next = timesteps[j + 1] if j + 1 < len(timesteps) else None
        eps = energy.eps(x, steps_of(x, i))
        value = track_held(held, value, i, x, eps, schedule, clip_x0)
        x = inpaint(ddim_step(x, eps, schedule, i, i_next, eta=eta, generator=generator, clip_x0=clip_x0))
        if held is not None:
            x = held.write(x, value, i_next)
        if i_next is not None and mcmc_steps > 0:
            t = steps_of(x, i_next)
            sigma = schedule.sigma[i_next].to(x).expand(x.shape[0])
            h = float(hs[i_next])
            free_here = free if held is None or value is None else held.free(free, i_next)
            accepted, cache = torch.zeros_like(accepted_total), None
            for _ in range(mcmc_steps):
                x_new, acc, cache = kernel(energy, x, t, h, sigma, generator, free_here, cache, **kernel_options)
                x = inpaint(x_new)
                if cache is not None and not torch.equal(x, x_new):
                    cache = None  # inpaint moved a free entry: recompute at the next step
                accepted += acc.to(accepted.dtype)
            accepted_total += accepted
            levels.append(i_next)
            sizes.append(h)
            rates.append(float(accepted.mean()) / mcmc_steps)
        if callback is not None:
            callback(i, x)
    if stats is not None:
        n_mcmc = max(len(levels) * mcmc_steps, 1)
        stats.update(levels=levels, step_sizes=sizes, accept_rate=rates,
                     accept_per_sample=accepted_total / n_mcmc,
                     mean_accept=float(accepted_total.mean()) / n_mcmc if levels else float("nan"))
    return x


def sample_ula(energy: Energy, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
               generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
               clip_x0: Clip | None = None, callback=None, mcmc_steps: int = MCMC_STEPS,
               step_size: float | torch.Tensor = STEP_SIZE, step_scale: str = STEP_SCALE, eta: float = MCMC_ETA,
               stats: dict | None = None, held: HeldRow | None = None) -> torch.Tensor:
    """Annealed ULA (Du et al. 2023): `mcmc_steps` unadjusted Langevin steps at each intermediate level."""
    return _annealed(ula_step, energy, x, schedule, timesteps, generator=generator, inpaint=inpaint, clip_x0=clip_x0,
                     callback=callback, mcmc_steps=mcmc_steps, step_size=step_size, step_scale=step_scale, eta=eta,
                     stats=stats, held=held)


def sample_mala(energy: Energy, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
                generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
                clip_x0: Clip | None = None, callback=None, mcmc_steps: int = MCMC_STEPS,
                step_size: float | torch.Tensor = STEP_SIZE, step_scale: str = STEP_SCALE, eta: float = MCMC_ETA,
                stats: dict | None = None, held: HeldRow | None = None) -> torch.Tensor:
    """Annealed MALA (Du et al. 2023): per-sample Metropolis test on U_t = E / sigma_t."""
    return _annealed(mala_step, energy, x, schedule, timesteps, generator=generator, inpaint=inpaint, clip_x0=clip_x0,
                     callback=callback, mcmc_steps=mcmc_steps, step_size=step_size, step_scale=step_scale, eta=eta,
                     stats=stats, held=held)


def sample_hmc(energy: Energy, x: torch.Tensor, schedule: NoiseSchedule, timesteps: list[int], *,
               generator: torch.Generator | None = None, inpaint: Inpaint | None = None,
               clip_x0: Clip | None = None, callback=None, mcmc_steps: int = MCMC_STEPS,
               step_size: float | torch.Tensor = STEP_SIZE, step_scale: str = STEP_SCALE, eta: float = MCMC_ETA,
               stats: dict | None = None, leapfrog: int = LEAPFROG,
               held: HeldRow | None = None) -> torch.Tensor:
    """Annealed HMC (Du et al. 2023): `leapfrog` leapfrog steps of size sqrt(2 h_t) per move,
    per-sample Metropolis test on H = E / sigma_t + |p|^2 / 2."""
    return _annealed(hmc_step, energy, x, schedule, timesteps, generator=generator, inpaint=inpaint, clip_x0=clip_x0,
                     callback=callback, mcmc_steps=mcmc_steps, step_size=step_size, step_scale=step_scale, eta=eta,
                     stats=stats, leapfrog=leapfrog, held=held)


ENERGY_SAMPLERS = {"reverse": sample_reverse, "ula": sample_ula, "mala": sample_mala, "hmc": sample_hmc}
