"""Networks: the energy wrapper and its two U-Net backbones.

Energy parameterization (Du et al. 2023, "Reduce, Reuse, Recycle"; the paper's Section
"Diffusion Models as Energy-Based Models"): a backbone f_theta maps the noisy image to an
image of the same shape, and the energy is the scalar

    E_theta(x, t, c) = 1/2 |x - f_theta(x, t, c)|^2,    eps_theta = grad_x E_theta / sqrt(1 - alpha_bar_t),

with f_theta = x - h_theta written as a residual, i.e. E = 1/2 |h_theta(x, t, c)|^2: at
initialization (h ~ 0) eps ~ 0, so the loss starts at 1 at every noise level.
The 1/sqrt(1 - alpha_bar_t) is the paper's: the ideal grad E is then x_t - sqrt(alpha_bar_t) x_0,
of order one at every noise level. (Without it, grad E would need curvature ~1/sigma_t^2 at
low noise; measured: such a model's noise error at t < 100 stayed above that of predicting
zero, and its samples did not denoise.)
Training supervises grad_x E with the denoising loss and so differentiates through a
gradient (double backprop); sampling needs one backward pass per step. Because eps is a
gradient of a scalar, energies can be added, mixed and negated (compose/).

Backbones (both take x (N, 18, K), t (N,) step indices, c (N, cfg.n_cond) condition):
  * UNet2d: the paper's Table Unet. The image is one channel, 18 x K, zero-padded to a size
    that halves three times; conv blocks (two 3x3 convs, layer norm, Swish) of 32, 64, 128,
    256 channels with max-pooling, then transposed convolutions back up with skip
    connections. The time (and condition) embedding enters every block through a linear layer.
  * UNet1d: a temporal U-Net in the style of Diffuser (Janner et al. 2022): the 18 rows are
    channels and convolutions run over the K nodes; K = 20 is halved twice (20, 10, 5).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..checks import is_int
from ..problem import MAX_K
from .representation import N_CHANNELS, N_COND, N_COND_STATE, TF_ROW
from .schedule import NoiseSchedule, cosine_schedule


@dataclass(frozen=True)
class NetConfig:
    arch: str = "unet1d"  # unet1d | unet2d
    K: int = 20
    dims: tuple[int, ...] = (32, 64, 128)  # channels per level
    emb_dim: int = 64  # time / condition embedding width
    kernel: int = 5  # temporal kernel (unet1d)
    blocks: int = 1  # residual blocks per level (unet1d)
    rows: tuple[int, ...] | None = None  # image rows the energy reads (None: all 18); a model of
    # part of the trajectory (the 3-DoF drag model: r, v, T) has zero gradient on the others
    # The condition also carries the initial state (representation.N_COND_STATE entries): the
    # whole trajectory depends on it, and seen only as node 0 of a noisy image it was followed
    # badly (issue "generative model": node 1 broke the dynamics 12x more than later nodes).
    # False in checkpoints made before it (their condition is the limits alone).
    cond_state: bool = False
    # t_f drawn down to this diffusion level and then held (samplers.HeldRow): trained with the
    # t_f row clean below it, so its low-noise steps refine the thrust for the t_f drawn above
    # instead of moving t_f to fit an imperfect thrust (0: never held; checkpoints before it)
    t_f_held_below: int = 0
    # t_f's energy from a regression of t_f onto the condition (TFHead) instead of the backbone,
    # where the condition poses a problem (unconditional draws keep the backbone's): the shipped
    # model's t_f is 1.0-2.1 % off the optimum (median) on fresh seeds, where the U-Net's t_f,
    # drawn above the hold, missed by 4-7 % (docs/journal.md, session 24). False: the backbone's
    t_f_head: bool = False

    @property
    def n_cond(self) -> int:
        return N_COND + (N_COND_STATE if self.cond_state else 0)

    @property
    def channels(self) -> int:
        return N_CHANNELS if self.rows is None else len(self.rows)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        rows = d.get("rows")
        cfg = cls(**{**d, "dims": tuple(d["dims"]), "rows": None if rows is None else tuple(rows)})
        cfg.check_sizes()
        return cfg

    def check_sizes(self) -> None:
        """ValueError unless every size is an integer in its range: a damaged or hostile
        model.json must not make the network allocate before its weights are compared."""
        sizes = {"K": (self.K, MAX_K), "emb_dim": (self.emb_dim, MAX_CHANNELS), "kernel": (self.kernel, 64),
                 "blocks": (self.blocks, 64), **{f"dims[{i}]": (d, MAX_CHANNELS) for i, d in enumerate(self.dims)}}
        for name, (value, top) in sizes.items():
            if not is_int(value, 1, top):
                raise ValueError(f"net {name} = {str(value)[:20]} is not an integer in [1, {top}]")
        if not 1 <= len(self.dims) <= 8:
            raise ValueError(f"net dims has {len(self.dims)} levels, not 1 to 8")
        if self.rows is not None and not (0 < len(self.rows) <= N_CHANNELS and len(set(self.rows)) == len(self.rows)
                                          and all(is_int(r, 0, N_CHANNELS - 1) for r in self.rows)):
            raise ValueError(f"net rows must be distinct image rows in [0, {N_CHANNELS - 1}]")


MAX_CHANNELS = 1024  # per U-Net level, and the embedding's width; the shipped unet1d has 128

ARCH_DEFAULTS = {
    "unet1d": NetConfig("unet1d", dims=(32, 64, 128), emb_dim=64, kernel=5, cond_state=True),
    "unet2d": NetConfig("unet2d", dims=(32, 64, 128, 256), emb_dim=32, kernel=3, cond_state=True),  # paper Table Unet
}


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """e_t = [sin(w t), cos(w t)], w_i = 10000^(-2i/d) (the paper's timestep embedding)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) * 2 / dim)
    args = t.float()[:, None] * freqs[None, :]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=1)


class Embedding(nn.Module):
    """Time embedding plus condition embedding, through a small MLP."""

    def __init__(self, dim: int, n_cond: int = N_COND) -> None:
        super().__init__()
        self.dim = dim
        self.time = nn.Sequential(nn.Linear(dim, 2 * dim), nn.SiLU(), nn.Linear(2 * dim, dim))
        self.cond = nn.Sequential(nn.Linear(n_cond, 2 * dim), nn.SiLU(), nn.Linear(2 * dim, dim))

    def forward(self, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return F.silu(self.time(sinusoidal_embedding(t, self.dim).to(c.dtype)) + self.cond(c))


# ---------------------------------------------------------------------------------------
# temporal 1-D U-Net
# ---------------------------------------------------------------------------------------

class ResBlock1d(nn.Module):
    def __init__(self, c_in: int, c_out: int, emb_dim: int, kernel: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.conv2 = nn.Conv1d(c_out, c_out, kernel, padding=kernel // 2)
        self.norm1, self.norm2 = nn.GroupNorm(1, c_out), nn.GroupNorm(1, c_out)
        self.emb = nn.Linear(emb_dim, c_out)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = F.silu(self.norm1(self.conv1(x))) + self.emb(emb)[:, :, None]
        h = F.silu(self.norm2(self.conv2(h)))
        return h + self.skip(x)


class UNet1d(nn.Module):
    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        if cfg.K % (2 ** (len(cfg.dims) - 1)):
            raise ValueError(f"unet1d halves K {len(cfg.dims) - 1} times; K = {cfg.K} is not divisible by "
                             f"{2 ** (len(cfg.dims) - 1)}")
        self.embed = Embedding(cfg.emb_dim, cfg.n_cond)
        k, e = cfg.kernel, cfg.emb_dim
        chans = [cfg.channels, *cfg.dims]
        def blocks(c_in: int, c_out: int) -> nn.ModuleList:
            return nn.ModuleList([ResBlock1d(c_in, c_out, e, k)] +
                                 [ResBlock1d(c_out, c_out, e, k) for _ in range(cfg.blocks - 1)])

        self.down, self.downsample = nn.ModuleList(), nn.ModuleList()
        for i, (a, b) in enumerate(zip(chans[:-1], chans[1:])):
            last = i == len(cfg.dims) - 1
            self.down.append(blocks(a, b))
            self.downsample.append(nn.Identity() if last else nn.Conv1d(b, b, 3, stride=2, padding=1))
        self.mid = ResBlock1d(cfg.dims[-1], cfg.dims[-1], e, k)
        self.up, self.upsample = nn.ModuleList(), nn.ModuleList()
        rev = list(reversed(cfg.dims))
        for a, b in zip(rev[:-1], rev[1:]):
            self.up.append(blocks(2 * a, b))
            self.upsample.append(nn.ConvTranspose1d(b, b, 4, stride=2, padding=1))
        self.final = ResBlock1d(2 * cfg.dims[0], cfg.dims[0], e, k)
        self.out = nn.Conv1d(cfg.dims[0], cfg.channels, 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        emb = self.embed(t, c)
        skips = []
        h = x
        for level, downsample in zip(self.down, self.downsample):
            for block in level:
                h = block(h, emb)
            skips.append(h)
            h = downsample(h)
        h = self.mid(h, emb)
        for level, upsample in zip(self.up, self.upsample):
            h = torch.cat([h, skips.pop()], dim=1)
            for block in level:
                h = block(h, emb)
            h = upsample(h)
        return self.out(self.final(torch.cat([h, skips.pop()], dim=1), emb))


# ---------------------------------------------------------------------------------------
# the paper's 2-D U-Net
# ---------------------------------------------------------------------------------------

class ConvBlock2d(nn.Module):
    """Two 3x3 convolutions, each followed by layer norm and Swish; the embedding is added."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.norm1, self.norm2 = nn.GroupNorm(1, c_out), nn.GroupNorm(1, c_out)
        self.emb = nn.Linear(emb_dim, c_out)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = F.silu(self.norm1(self.conv1(x))) + self.emb(emb)[:, :, None, None]
        return F.silu(self.norm2(self.conv2(h)))


class UNet2d(nn.Module):
    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.levels = len(cfg.dims)
        m = 2 ** (self.levels - 1)
        self.H, self.W = cfg.channels, cfg.K
        self.pad_h, self.pad_w = -self.H % m, -self.W % m  # pad so the image halves cleanly
        e = cfg.emb_dim
        self.embed = Embedding(e, cfg.n_cond)
        chans = [1, *cfg.dims]
        self.down = nn.ModuleList(ConvBlock2d(a, b, e) for a, b in zip(chans[:-1], chans[1:]))
        rev = list(reversed(cfg.dims))
        self.upsample = nn.ModuleList(nn.ConvTranspose2d(a, b, 2, stride=2) for a, b in zip(rev[:-1], rev[1:]))
        self.up = nn.ModuleList(ConvBlock2d(2 * b, b, e) for b in rev[1:])
        self.out = nn.Conv2d(cfg.dims[0], 1, 3, padding=1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        emb = self.embed(t, c)
        h = F.pad(x[:, None], (0, self.pad_w, 0, self.pad_h))
        skips = []
        for i, block in enumerate(self.down):
            h = block(h, emb)
            if i < self.levels - 1:
                skips.append(h)
                h = F.max_pool2d(h, 2)
        for upsample, block in zip(self.upsample, self.up):
            h = block(torch.cat([upsample(h), skips.pop()], dim=1), emb)
        return self.out(h)[:, 0, : self.H, : self.W]


BACKBONES = {"unet1d": UNet1d, "unet2d": UNet2d}

# On CPU, which convolution kernels are faster for the few samples a warm start or a single
# draw needs depends on the host. On 2026-12-15's host ATen's own kernels (one thread) beat
# oneDNN up to 8 samples (8 x 5 DDIM steps 0.043 s against 0.069 s) and fell off a cliff from
# 16; on 2026-12-17's (AMD EPYC, AVX2) ATen's were 2-4x slower from 4 samples up (8 x 5 steps
# 0.27 s against 0.075 s; the student's 8 samples 11.9 ms against 7.5 ms) and tied at 1 and 2.
# Both agree at 1-2 network rows, so only those run on ATen's kernels, in one thread (a second
# thread only waits for work this small). What counts is the batch the network sees: a guided
# draw of n samples is 2n rows. Evidence: docs/recipes/conv_backend.md, docs/journal.md.
SMALL_BATCH = 2
SMALL_BATCH_THREADS = 1


@contextlib.contextmanager
def cpu_kernels_for(x: torch.Tensor, rows: int | None = None):
    """Run the network on x (`rows`: the batch the network sees, if not x's) with oneDNN off
    and SMALL_BATCH_THREADS threads for CPU batches of at most SMALL_BATCH rows (the same
    numbers to float round-off); every other setting is left alone, and both are restored on
    exit."""
    if x.device.type != "cpu" or (x.shape[0] if rows is None else rows) > SMALL_BATCH:
        yield
        return
    mkldnn, threads = torch.backends.mkldnn, torch.get_num_threads()
    was_enabled = mkldnn.set_flags(_enabled=False, _fp32_precision=None)[0]
    torch.set_num_threads(min(SMALL_BATCH_THREADS, threads))
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        mkldnn.set_flags(_enabled=was_enabled, _fp32_precision=None)


class TFHead(nn.Module):
    """t_f's part of the energy, 1/2 sum_k (x_t,k - sqrt(alpha_bar_t) g(c)_k)^2 over the t_f row:
    a Gaussian around the scaled t_f g(c) that an MLP regresses from the condition. Its gradient,
    x_t - sqrt(alpha_bar_t) g, is the ideal one where t_f is a function of the condition (it is,
    of the problem), so the x_0 estimate of t_f is g(c) at every level. Its denoising loss is a
    regression of g onto the example's t_f, weighted alpha_bar_t / (1 - alpha_bar_t)."""

    def __init__(self, cfg: NetConfig, width: int = 256) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(cfg.n_cond, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, width), nn.SiLU(), nn.Linear(width, cfg.K))

    def forward(self, c: torch.Tensor) -> torch.Tensor:
        """(N, K) the scaled t_f row g(c)."""
        return self.mlp(c)

    def energy(self, x: torch.Tensor, root_alpha_bar: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """(N,) given root_alpha_bar (N,) at each sample's level."""
        return 0.5 * (x[:, TF_ROW] - root_alpha_bar[:, None] * self(c)).pow(2).sum(1)


class EnergyModel(nn.Module):
    """E_theta(x, t, c) = 1/2 |h_theta(x, t, c)|^2 and eps_theta = grad E / sigma_t.

    sigma_t = sqrt(1 - alpha_bar_t) is the noise schedule's (NoiseSchedule.sigma), the one the
    model is trained and sampled with: `schedule`, or, where none is given yet, the default
    cosine one; a TrajDiffuser binds its own (the checkpoint's, model.json) with use_schedule,
    so that the sampler's alpha_bar and the network's sigma are one schedule."""

    def __init__(self, cfg: NetConfig, schedule: NoiseSchedule | None = None) -> None:
        super().__init__()
        if cfg.arch not in BACKBONES:
            raise ValueError(f"arch '{cfg.arch}' is not known (allowed: {', '.join(BACKBONES)})")
        self.cfg = cfg
        self.backbone = BACKBONES[cfg.arch](cfg)
        # a constant of the schedule: not in the state dict
        self.register_buffer("sigma", (schedule or cosine_schedule()).sigma, persistent=False)
        self.rows = None if cfg.rows is None else list(cfg.rows)
        if cfg.t_f_head and (cfg.rows is not None or not cfg.cond_state):
            raise ValueError("a t_f head needs the whole image and the initial state in the condition")
        self.t_f_head = TFHead(cfg) if cfg.t_f_head else None

    def use_schedule(self, schedule: NoiseSchedule) -> "EnergyModel":
        """Take sigma_t from `schedule` (keeping the buffer's dtype and device); returns self."""
        self.sigma = schedule.sigma.to(self.sigma)
        return self

    def energy(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor, guidance: float = 0.0) -> torch.Tensor:
        """(N,) energies, 1/2 |x - f|^2 with f = x - h: 1/2 |h(x, t, c)|^2 (on cfg.rows of x).

        guidance w > 0: classifier-free guidance (Ho & Salimans 2022) of the conditioned rows,
        (1 + w) E(x, t, c) - w E(x, t, 0), whose gradient is eps_c + w (eps_c - eps_u); the
        training's condition dropout taught the network both. Rows with c = 0 are unchanged.

        With a t_f head, on the rows whose condition carries the initial state (a posed problem,
        whose optimum's t_f the head regresses) the t_f row's gradient is the head's alone (the
        backbone still reads the row), and it is not guided: guidance would push t_f past the
        regression, by w (g(c) - g(0)). Rows without it (unconditional, vehicle-only draws, whose
        initial state is drawn too) keep the backbone's t_f."""
        x, head = self._read(x, t, c)
        if self.guided(guidance, c):
            n = x.shape[0]
            both = self._plain_energy(torch.cat([x, x]), torch.cat([t, t]), torch.cat([c, torch.zeros_like(c)]))
            return (1 + guidance) * both[:n] - guidance * both[n:] + head
        return self._plain_energy(x, t, c) + head

    def _read(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | float]:
        """The rows the backbone reads (cfg.rows; a posed row's t_f detached) and the t_f head's
        energy (0 without a head): the parts of `energy` that guidance leaves alone."""
        if self.rows is not None:
            x = x[:, self.rows]
        head = 0.0
        if self.t_f_head is not None:
            posed = c[:, -1] > 0.5  # the initial state's flag (representation.condition)
            head = self.t_f_head.energy(x, (1 - self.sigma.to(x)[t] ** 2).sqrt(), c) * posed.to(x.dtype)
            t_f_row = x[:, TF_ROW:]
            x = torch.cat([x[:, :TF_ROW], torch.where(posed.view(-1, 1, 1), t_f_row.detach(), t_f_row)], dim=1)
        return x, head

    def guided_eps_and_conditioned(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor,
                                   guidance: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(energy(x, t, c, guidance), eps(x, t, c, guidance), eps(x, t, c)), detached, from the
        one network pass over the conditioned and unconditioned rows that guidance makes anyway:
        each half's gradient is taken on its own, and the guided one is their combination.
        (A composition that reads the conditioned model's x_0 estimate, compose/energy.OnEstimate,
        needs the unguided eps at the same x: this saves it a second network pass.)"""
        n = x.shape[0]
        with torch.enable_grad(), cpu_kernels_for(x, rows=2 * n):
            x2 = torch.cat([x, x]).detach().requires_grad_(True)
            t2 = torch.cat([t, t])
            read, head = self._read(x2, t2, torch.cat([c, c]))  # each half carries the head once
            rows = self._plain_energy(read, t2, torch.cat([c, torch.zeros_like(c)])) + head
            (grad,) = torch.autograd.grad(rows.sum(), x2)
        grad = grad / self.sigma.to(grad)[t2].view(-1, *([1] * (grad.dim() - 1)))
        rows, eps_c, eps_u = rows.detach(), grad[:n], grad[n:]
        # (1 + w)(P_c + head) - w (P_u + head) = (1 + w) P_c - w P_u + head: `energy` exactly
        return ((1 + guidance) * rows[:n] - guidance * rows[n:], (1 + guidance) * eps_c - guidance * eps_u, eps_c)

    @staticmethod
    def guided(guidance: float, c: torch.Tensor) -> bool:
        """Whether energy(guidance, c) evaluates the network twice (conditioned and not)."""
        return bool(guidance) and bool(c.any())

    def _plain_energy(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return 0.5 * self.backbone(x, t, c).pow(2).flatten(1).sum(1)

    def eps(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor, create_graph: bool = False,
            guidance: float = 0.0) -> torch.Tensor:
        """grad_x E / sigma_t: the predicted noise (guidance: see energy). create_graph=True for
        training (double backprop)."""
        with torch.enable_grad(), cpu_kernels_for(x, rows=x.shape[0] * (2 if self.guided(guidance, c) else 1)):
            x = x if x.requires_grad else x.detach().requires_grad_(True)
            energy = self.energy(x, t, c, guidance).sum()
            (grad,) = torch.autograd.grad(energy, x, create_graph=create_graph)
        return grad / self.sigma.to(grad)[t].view(-1, *([1] * (grad.dim() - 1)))

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
