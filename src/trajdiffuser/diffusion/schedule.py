"""The noise schedule: cosine beta schedule of Nichol & Dhariwal (2021), s = 0.008, T = 1000.

alpha_bar(t) = f(t) / f(0) with f(t) = cos^2((t/T + s) / (1 + s) * pi/2), and
beta_t = 1 - alpha_bar(t) / alpha_bar(t-1), clipped at 0.999 (as Nichol & Dhariwal do, so the
last step does not divide by zero). Index 0 of every array is diffusion step t = 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class NoiseSchedule:
    T: int
    betas: torch.Tensor  # (T,) beta_t for t = 1..T
    alphas: torch.Tensor  # 1 - beta_t
    alpha_bar: torch.Tensor  # prod_{s <= t} alpha_s
    alpha_bar_prev: torch.Tensor  # alpha_bar_{t-1}, with alpha_bar_0 = 1

    @property
    def sigma(self) -> torch.Tensor:
        """sigma_t = sqrt(1 - alpha_bar_t) (T,): level t's noise scale (eps = grad E / sigma_t, networks.py)."""
        return (1 - self.alpha_bar).sqrt()

    def posterior_variance(self) -> torch.Tensor:
        """beta~_t = beta_t (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t), the DDPM reverse variance."""
        return self.betas * (1 - self.alpha_bar_prev) / (1 - self.alpha_bar)

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise; t holds 0-based step indices."""
        ab = self.alpha_bar[t].view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise


def cosine_schedule(T: int = 1000, s: float = 0.008) -> NoiseSchedule:
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    steps = torch.arange(T + 1, dtype=torch.float64)
    f = torch.cos((steps / T + s) / (1 + s) * math.pi / 2) ** 2
    alpha_bar_full = f / f[0]
    betas = (1 - alpha_bar_full[1:] / alpha_bar_full[:-1]).clamp(max=0.999)
    alphas = 1 - betas
    alpha_bar = torch.cumprod(alphas, 0)
    alpha_bar_prev = torch.cat([torch.ones(1, dtype=torch.float64), alpha_bar[:-1]])
    to32 = lambda x: x.to(torch.float32)  # noqa: E731
    return NoiseSchedule(T, to32(betas), to32(alphas), to32(alpha_bar), to32(alpha_bar_prev))
