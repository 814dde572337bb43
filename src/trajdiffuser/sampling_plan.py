"""The sampling plan: which sampler draws, over how many steps, with which MCMC settings.

One function decides it, `resolve_plan`; TrajDiffuser.sample, compose.draw and
compose.sample_composed, land (guidance.LandSettings.plan), the warm-started generation
(warm_starts.WarmStarts) and the CLI all ask it, and every default is written here once. The
plan is frozen and concrete (no "auto", no None steps). As k-diffusion's samplers take their
sigmas from outside, the diffusion steps a sampler visits are chosen outside the sampler:
`timesteps(schedule, plan)`, passed to diffusion/samplers.py and compose/mcmc.py.

Samplers: ddim | ddpm | distilled are the model's own (a noise prediction, or the one-pass
student); reverse | ula | mala | hmc sample an energy (compose/, the model's alone or a
composition). `auto` (land's default): the distilled sampler where the model has one and
nothing is composed, else DDIM.

This module imports neither torch nor the model: light modules (guidance, warm_starts, the
CLI's parser) import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from .checks import is_finite, is_int
from .errors import UserError

# the model's own DDIM (TrajDiffuser.sample, `sample`, `evaluate`): 20 network evaluations a
# draw, so 10 steps with guidance (two evaluations a step; since session 25 one above
# GUIDANCE_BELOW, 16 in all) and 20 without (an unconditioned draw, or guidance 0), spaced by
# the power DDIM_SPACING (t_i = T (i / steps)^1.5, denser at low noise, where the last x_0
# estimates are taken). Conditioned, on 5 held-out seeds every
# state group's dynamics defect at least as good as 20 evenly spaced guided steps at half the
# cost; unconditioned, 10 steps were worse (the paper protocol's thrust rows), 20 as good as
# before (docs/journal.md, session 15)
DDIM_STEPS = 10
DDIM_STEPS_UNGUIDED = 20
DDIM_SPACING = 1.5
# training's chain term (train --physics-chain) runs the last this many steps of that plan by
# default (89, 32, 0 of 1000)
CHAIN_STEPS = 3
# reverse diffusion of an energy (a composition): the model's own DDIM steps, 10 spaced by
# DDIM_SPACING, and the annealed MCMC's levels spaced by it too: the model's low-noise
# fine-tunes trained those levels. On fresh seeds (100 unconditional samples, the STC by
# product): reverse 0.0-0.55 % of nodes violating against 2.05-2.25 % over 20 even steps, at the
# same dynamics; MALA 0.0-0.4 % at 0.69-0.73x the plain samples' dynamics against 0.1-0.65 %
# at 0.78-0.83x over even levels (docs/journal.md, session 22). `--spacing 1`: even, as before.
REVERSE_STEPS = 10
# land and the warm-started generation: 8 warm starts x 5 DDIM steps need the SCvx iterations of 8 x 10
# at half the sampling time; 3 steps cost an iteration (guidance.py, docs/journal.md)
LAND_STEPS = 5
# land --compose: reverse DDIM over 10 even steps, the model's term guided. On STC problems
# (V_alpha 2, 10 deg; 30 problems of seed 20261245) the product needed 8 SCvx iterations (median)
# and the negation 7 against 9 and 9 over 5 steps (cold 20; docs/journal.md, session 16)
LAND_COMPOSED_STEPS = 10
# ... spaced as the model's own DDIM: the default model (session 24) was trained on those levels,
# and on STC problems its product's landings took 8 / 9 median iterations against 9 / 9 over even
# steps (91 problems each of seeds 20261352 / 49; docs/journal.md, session 24). (The drawn-states
# model took 8 over even steps against 9 spaced: session 22.)
LAND_COMPOSED_SPACING = DDIM_SPACING
# annealed MCMC: noise levels. 10, not more: with the STC composed by product, 10 levels left
# 0.6 % of nodes violating, 20 levels 0.9 %, 50 levels 2.1 %, at the same dynamics and 5x the
# time (4 fresh seeds; docs/journal.md, session 14, "composition defaults")
MCMC_LEVELS = 10
MCMC_STEPS = 4  # annealed MCMC: MCMC steps at every intermediate level
STEP_SIZE = 0.05  # h_t = STEP_SIZE x the step scale's base at level t (compose/mcmc.mcmc_step_sizes)
STEP_SCALES = ("sigma2", "beta", "constant")  # base: 1 - alpha_bar_t | beta_t | 1
STEP_SCALE = "sigma2"
LEAPFROG = 3  # HMC: leapfrog steps per move
DDIM_ETA = 0.0  # DDIM: deterministic given x_T
# classifier-free guidance of the model's energy on a conditioned draw, by its own samplers
# (ddim / ddpm) and composed: eps_c + w (eps_c - eps_u), networks.EnergyModel.energy; measured
# in docs/benchmarks.md (composed: land --compose on STC problems, docs/journal.md session 16)
GUIDANCE = 1.0
# ... and by the model's own ddim / ddpm only at the levels t <= GUIDANCE_BELOW (of T = 1000):
# guidance in a limited interval (Kynkaenniemi et al. 2024). Above it the draw is unguided, one
# network evaluation a step instead of two: 10 DDIM steps spaced by 1.5 cost 16 evaluations, not
# 20. On 3 held-out seeds (20 problems x 10 draws) the unguided high-noise steps left every state
# group's defect within 0.02 of fully guided draws (r 0.20-0.24 against 0.19-0.23), where no
# guidance at all doubles r (0.43-0.47) and guiding only above 200 raises it to 0.27-0.30: the
# low-noise steps are the ones guidance serves (docs/journal.md, session 25). That holds for a
# posed problem, whose initial state is inpainted and in the condition; a draw conditioned on
# the vehicle alone (boundary=False) needs the high-noise guidance for its thrust (the
# paper-vehicle protocol: 15 and 13 of 16 below the paper's MSE guided below 400, 16 and 15
# guided everywhere), so it keeps guidance at every level, as do composed energies and land's
# own steps, as they were measured.
GUIDANCE_BELOW = 400
MCMC_ETA = 1.0  # annealed MCMC: its reverse steps are DDPM-like (with all T levels, DDPM itself)

# a composition's sampler where none is named (sample, evaluate, compose.draw; land keeps reverse
# DDIM, over LAND_COMPOSED_STEPS): annealed MALA, but reverse DDIM for a
# spec with a negation. Measured on 4 fresh seeds (50 unconditional samples, STC V_alpha 2,
# 10 deg; docs/journal.md, session 14, "composition defaults"): the product by reverse DDIM leaves 2.2 % of
# nodes violating against MALA's 0.6 % (at 0.8x the dynamics); the negation by reverse 0.1 %
# at 0.54x the plain samples' dynamics, by MALA over 10 levels 0.2 % at 2.0x.
COMPOSED_SAMPLER = "mala"
NEGATION_SAMPLER = "reverse"

MODEL_SAMPLER_NAMES = ("ddim", "ddpm", "distilled")
ENERGY_SAMPLER_NAMES = ("reverse", "ula", "mala", "hmc")
SAMPLER_NAMES = MODEL_SAMPLER_NAMES + ENERGY_SAMPLER_NAMES  # what --sampler takes (land adds "auto")
MCMC_SAMPLER_NAMES = ("ula", "mala", "hmc")
REVERSE_METHODS = ("ddim", "ddpm")
NOT_AN_ENERGY = ("sampler 'distilled' is not an energy and cannot sample a composition; "
                 "use reverse, ula, mala or hmc")


@dataclass(frozen=True)
class SamplerSettings:
    """How to sample an energy, as asked (`--sampler` and its options on the CLI); resolve_plan
    makes it concrete. steps None: the sampler's default (reverse ddim: REVERSE_STEPS,
    LAND_COMPOSED_STEPS in land; reverse ddpm: T; MCMC: MCMC_LEVELS)."""

    sampler: str = "reverse"  # reverse | ula | mala | hmc
    steps: int | None = None  # reverse steps or MCMC noise levels
    method: str = "ddim"  # reverse only: ddim | ddpm
    mcmc_steps: int = MCMC_STEPS  # MCMC steps at every intermediate level
    step_size: float = STEP_SIZE  # h_t = step_size * step-scale base at level t (mcmc.mcmc_step_sizes)
    step_scale: str = STEP_SCALE  # sigma2 | beta | constant
    leapfrog: int = LEAPFROG  # HMC leapfrog steps per move

    def __post_init__(self) -> None:
        if self.sampler not in ENERGY_SAMPLER_NAMES:
            raise UserError(f"--sampler '{self.sampler}' is not known (allowed: {', '.join(ENERGY_SAMPLER_NAMES)})")
        if self.method not in REVERSE_METHODS:
            raise UserError(f"reverse method must be ddim or ddpm, got {self.method!r}")
        for name, low in (("steps", 1), ("mcmc_steps", 0), ("leapfrog", 1)):
            value = getattr(self, name)
            if value is None and name == "steps":
                continue
            if not is_int(value, low):
                raise UserError(f"{name} must be an integer >= {low}, got {str(value)[:40]}")
        if not is_finite(self.step_size, 0, above=True):
            raise UserError(f"step_size must be a finite number > 0, got {str(self.step_size)[:40]}")
        if self.step_scale not in STEP_SCALES:
            raise UserError(f"--step-scale must be one of {', '.join(STEP_SCALES)}, got {self.step_scale!r}")

    def to_dict(self, model) -> dict:
        """These settings with the steps `model` draws them with (resolve_plan)."""
        return resolve_plan(model, sampling=self).to_dict()


@dataclass(frozen=True)
class SamplingPlan:
    """What a draw runs, every choice made (resolve_plan makes it)."""

    sampler: str  # ddim | ddpm | distilled: the model's own; reverse | ula | mala | hmc: an energy (compose/)
    steps: int  # reverse steps or noise levels (distilled: 1, one network pass)
    method: str = "ddim"  # the reverse update: ddim | ddpm (ddim / ddpm: the sampler; MCMC: DDIM with MCMC_ETA)
    mcmc_steps: int = MCMC_STEPS
    step_size: float = STEP_SIZE
    step_scale: str = STEP_SCALE
    leapfrog: int = LEAPFROG
    guidance: float = 0.0  # classifier-free guidance weight (of the model's energy, alone or composed)
    # guided only at levels t <= this: T - 1 is every level; None: unguided, or every level of a
    # schedule not known when the plan was made (a ModelFacts without T)
    guidance_below: int | None = None
    spacing: float = 1.0  # the power of the steps' spacing on the schedule (ddim_timesteps; 1: even)

    @property
    def composed(self) -> bool:
        """True: an energy is sampled (compose.sample_composed), not the model's own sampler."""
        return self.sampler in ENERGY_SAMPLER_NAMES

    @property
    def schedule_steps(self) -> int | None:
        """The steps on the noise schedule: None for the distilled sampler (one network pass, no
        schedule), as land's reports and warm-started stores record it."""
        return None if self.sampler == "distilled" else self.steps

    def to_dict(self) -> dict:
        return {"sampler": self.sampler, "steps": self.steps, "method": self.method, "mcmc_steps": self.mcmc_steps,
                "step_size": self.step_size, "step_scale": self.step_scale, "leapfrog": self.leapfrog,
                "guidance": self.guidance, "guidance_below": self.guidance_below, "spacing": self.spacing}


@dataclass(frozen=True)
class ModelFacts:
    """What resolve_plan needs of a model: its schedule's T (None: unknown, a stand-in without
    a schedule) and whether it has a distilled sampler. A model's files give them before the
    model loads (warm_starts.py)."""

    T: int | None
    has_student: bool = False


def facts_of(model) -> ModelFacts:
    """ModelFacts of a TrajDiffuser (or of anything with its `schedule` and `student`)."""
    if isinstance(model, ModelFacts):
        return model
    schedule = getattr(model, "schedule", None)
    return ModelFacts(None if schedule is None else int(schedule.T), getattr(model, "student", None) is not None)


def composed_request(sampler: str | None, steps: int | None = None, compose: dict | None = None,
                     **options) -> SamplerSettings | None:
    """The energy sampling that `sampler` asks for, with `compose` (a spec or None) and the MCMC
    `options` (SamplerSettings' fields); None: the model's own sampler (auto | ddim | ddpm |
    distilled, nothing composed). With a composition, auto / ddim / ddpm are reverse diffusion
    by that update, and sampler None (none named) is COMPOSED_SAMPLER (NEGATION_SAMPLER for a
    spec with a negation)."""
    if compose is None and sampler not in ENERGY_SAMPLER_NAMES:
        return None
    if sampler is None:
        sampler = NEGATION_SAMPLER if _has_negation(compose) else COMPOSED_SAMPLER
    if sampler == "distilled":
        raise UserError(NOT_AN_ENERGY)
    _check_name(sampler)
    name = sampler if sampler in MCMC_SAMPLER_NAMES else "reverse"
    return SamplerSettings(name, steps=steps, method="ddpm" if sampler == "ddpm" else "ddim", **options)


def _has_negation(spec) -> bool:
    """Whether a composition spec (compose/spec.py's dict form) holds a negation anywhere."""
    if isinstance(spec, dict):
        return spec.get("op") == "negation" or any(_has_negation(t) for t in spec.get("terms", ()))
    return False


def resolve_plan(model, sampler: str | None = "auto", steps: int | None = None, *, compose: dict | None = None,
                 sampling: SamplerSettings | None = None, for_land: bool = False,
                 guidance: float | None = None, spacing: float | None = None,
                 conditioned: bool = True, guidance_below: int | None = None,
                 posed: bool = True) -> SamplingPlan:
    """The one rule for which sampler and how many steps.

    model: a TrajDiffuser (or ModelFacts). sampler: auto | ddim | ddpm | distilled | reverse |
    ula | mala | hmc, or None (none named: ddim; with a composition, composed_request's).
    steps None: the sampler's default (distilled 1; ddpm all T; the model's DDIM DDIM_STEPS
    guided, DDIM_STEPS_UNGUIDED unguided, in land LAND_STEPS; reverse REVERSE_STEPS, in land
    LAND_COMPOSED_STEPS; MCMC
    MCMC_LEVELS); `auto` picking the distilled sampler
    ignores `steps`. compose: a composition spec (compose/spec.py), sampled by an energy
    sampler. sampling: SamplerSettings, the energy sampling asked for, which decides the sampler
    and its options (its steps, else `steps`). for_land: land's defaults (few DDIM steps).
    guidance None: GUIDANCE, for the model's own ddim / ddpm and for the model's term of a
    composition (compose.ModelEnergy), none for the distilled student (one pass); an
    unconditioned draw (`conditioned` False) has none. guidance_below None: the model's own
    ddim / ddpm (not land's) are guided at the levels t <= GUIDANCE_BELOW where the draw is
    `posed` (its condition carries the initial state), every other draw (a vehicle-only one,
    boundary=False; composed energies; land's) at every level; a level: that limit, for the
    model's own draws only (T - 1: every level). spacing None: DDIM_SPACING (ddim_timesteps'
    power) for the model's own ddim, reverse DDIM and the MCMC levels; land's own few ddim steps
    are even, its composed reverse steps LAND_COMPOSED_SPACING; DDPM visits every level."""
    facts = facts_of(model)
    if sampling is None:
        sampling = composed_request(sampler, steps, compose)
    elif sampling.steps is not None:
        steps = sampling.steps
    if sampling is not None:
        name, method, limited_guidance = sampling.sampler, sampling.method, False
        options = dict(mcmc_steps=sampling.mcmc_steps, step_size=sampling.step_size,
                       step_scale=sampling.step_scale, leapfrog=sampling.leapfrog)
        if method == "ddim" or name in MCMC_SAMPLER_NAMES:  # DDPM visits every level
            options["spacing"] = (_check_spacing(spacing) if spacing is not None
                                  else LAND_COMPOSED_SPACING if for_land and name == "reverse" else DDIM_SPACING)
    else:
        name, options = sampler or "ddim", {}  # none named, nothing composed: the model's DDIM
        if name == "auto":
            name = "distilled" if facts.has_student else "ddim"
            steps = None if name == "distilled" else steps
        _check_name(name)
        method = "ddpm" if name == "ddpm" else "ddim"
        if name == "ddim":  # land's few steps stay even: its warm starts were measured so
            options["spacing"] = _check_spacing(spacing) if spacing is not None else 1.0 if for_land else DDIM_SPACING
        limited_guidance = not for_land  # the model's own ddim / ddpm outside land
    if name != "distilled":  # every sampler of the energy; the student makes one unguided pass
        w = GUIDANCE if guidance is None else _check_guidance(guidance)
        options["guidance"] = w if conditioned else 0.0
    elif guidance is not None:
        _check_guidance(guidance)  # asked of the student: checked, and ignored
    if spacing is not None:
        _check_spacing(spacing)  # asked of DDPM or the student: checked, and ignored
    guided = bool(options.get("guidance"))
    if guidance_below is not None:
        if not limited_guidance:
            raise UserError("guidance-below limits the guidance of the model's own ddim / ddpm draws; composed "
                            "energies and land's steps are guided at every level")
        _check_guidance_below(guidance_below, facts.T)
    if guided:  # the highest level guided: T - 1 (or None, T unknown) is every level
        every = None if facts.T is None else facts.T - 1
        below = (guidance_below if guidance_below is not None else GUIDANCE_BELOW if posed else every
                 ) if limited_guidance else every
        options["guidance_below"] = below if every is None else min(below, every)
    return SamplingPlan(name, _steps(name, method, steps, facts, for_land, guided), method, **options)


def _check_spacing(p) -> float:
    if not is_finite(p, 1, 4):
        raise UserError(f"spacing must be a number in [1, 4], got {str(p)[:40]}")
    return float(p)


def _check_guidance_below(level, T: int | None) -> None:
    if not is_int(level, 0, T - 1 if T is not None else None):
        raise UserError(f"guidance-below must be a diffusion level in [0, {T - 1 if T is not None else 'T - 1'}], "
                        f"got {str(level)[:40]}")


def _check_guidance(w) -> float:
    if not is_finite(w, 0, 20):
        raise UserError(f"guidance must be a number in [0, 20], got {str(w)[:40]}")
    return float(w)


def timesteps(schedule, plan: SamplingPlan) -> list[int]:
    """The 0-based diffusion steps `plan` visits on `schedule`, high to low: what a sampler of
    diffusion/samplers.py or compose/mcmc.py takes as `timesteps`."""
    if plan.sampler == "distilled":
        raise ValueError("the distilled sampler makes one network pass: it visits no diffusion steps")
    return ddim_timesteps(schedule.T, plan.steps, plan.spacing)


def ddim_timesteps(T: int, steps: int, spacing: float = 1.0) -> list[int]:
    """`steps` 0-based step indices, leading (Song et al.'s DDIM): t_i = T (i / steps)^spacing
    for i = 0 .. steps - 1, each at least one above the one before. spacing 1 is even (0,
    T/steps, ..., T - T/steps); a larger power puts more steps at low noise (t_i ~ i^spacing, as
    Karras et al.'s rho spaces sigmas). The first step is below T - 1 (950 of 1000 for 20 even
    steps) because the cosine schedule's last level (alpha_bar ~ 2e-9) would amplify the
    noise-prediction error of the first x_0 estimate ~2e4-fold. Returned from high to low;
    steps = T is every step (DDPM's)."""
    if not 1 <= steps <= T:
        raise UserError(f"steps must be in [1, {T}], got {steps}")
    if _check_spacing(spacing) == 1:
        return sorted({round(i * T / steps) for i in range(steps)}, reverse=True)
    out: list[int] = []
    for i in range(steps):  # T (i/steps)^p <= T - 1 for i < steps <= T, so the +1 floor stays below T
        out.append(max(round(T * (i / steps) ** spacing), out[-1] + 1 if out else 0))
    return out[::-1]


def _check_name(name: str) -> None:
    if name not in ("auto",) + SAMPLER_NAMES:
        raise UserError(f"sampler '{name}' is not known (allowed: auto, {', '.join(SAMPLER_NAMES)})")


def _steps(name: str, method: str, steps: int | None, facts: ModelFacts, for_land: bool, guided: bool) -> int:
    """The number of steps `name` runs: `steps` checked, or the sampler's default."""
    T = facts.T
    if name == "distilled":
        if not facts.has_student:
            raise UserError("sampler 'distilled': this model has no distilled sampler (MODEL_DIR/distilled; "
                            "make one with `trajdiffuser distill`)")
        if steps not in (None, 1):
            raise UserError(f"sampler 'distilled' takes one step, got steps={steps}")
        return 1
    if method == "ddpm" and name in ("ddpm", "reverse"):
        if T is None:
            raise UserError("DDPM runs all T steps of the model's schedule, and this model has none")
        if steps not in (None, T):
            raise UserError(f"DDPM runs all T = {T} steps; use DDIM for fewer (got steps={steps})")
        return T
    if steps is None:
        steps = (MCMC_LEVELS if name in MCMC_SAMPLER_NAMES else LAND_COMPOSED_STEPS if for_land and name == "reverse"
                 else LAND_STEPS if for_land
                 else (DDIM_STEPS if guided else DDIM_STEPS_UNGUIDED) if name == "ddim" else REVERSE_STEPS)
    if not is_int(steps, 1, T):
        raise UserError(f"steps must be in [1, {T if T is not None else 'T'}], got {str(steps)[:40]}")
    return int(steps)
