"""C-TrajDiffuser: compose the trained energy with other energies and sample the result.

    from trajdiffuser.compose import ModelEnergy, ConstraintEnergy, Negation, stc_aoa, sample_reverse
    from trajdiffuser.sampling_plan import ddim_timesteps
    base = ModelEnergy(model, model.condition(None, n))
    stc = ConstraintEnergy(stc_aoa(V_alpha=2.0, alpha_max_deg=10.0), model.scaler, lam=10.0)
    product = base + stc                                                # paper Eq. prod
    negation = Negation(base, ConstraintEnergy(stc_aoa(), model.scaler, negate=True))  # Eq. neg
    x_T = torch.randn(n, 18, K, generator=g)
    x = sample_reverse(product, x_T, model.schedule, ddim_timesteps(model.schedule.T, 20), generator=g)
    z, t_f = model.scaler.decode(x)

On the CLI and in land(): spec.py parses `--compose product:stc_aoa` (or a JSON / TOML spec
file) into such an energy, sampling.py samples it (SamplerSettings: reverse | ula | mala |
hmc; resolved by sampling_plan.resolve_plan), drag.py loads the 3-DoF drag model it composes with.

energy.py: the algebra (Product, Mixture, Negation, ConstraintEnergy); constraints.py: the
velocity-triggered angle-of-attack STC and other inequalities in torch; dynamics.py: the 6-DoF
equations of motion in torch, as a constraint (the dynamics added at sampling time); mcmc.py: reverse
diffusion on the composed eps and annealed ULA / MALA / HMC (Du et al. 2023).
"""

from .constraints import (Inequality, all_of, body_axis, gimbal, glideslope, inequality, max_time, stc_aoa,
                          stc_aoa_violation, thrust_bounds)
from .energy import ConstraintEnergy, Energy, Mixture, ModelEnergy, Negation, OnEstimate, Product, level_sigma
from .drag import SHIPPED_DRAG_MODEL, load_drag_model
from .dynamics import Dynamics6DoF, dynamics_defect, interval_defects
from .sampling import SamplerSettings, draw, sample_composed
from .spec import LEAVES, OPS, SHORTHANDS, ComposeError, Composition, build, describe, parse_spec
from .mcmc import (ENERGY_SAMPLERS, KERNELS, free_entries, hmc_step, mala_step, mcmc_step_sizes, sample_hmc,
                   sample_mala, sample_reverse, sample_ula, ula_step)

__all__ = [
    "Energy", "ModelEnergy", "Product", "Mixture", "Negation", "ConstraintEnergy", "OnEstimate", "level_sigma",
    "Inequality", "inequality", "all_of", "body_axis", "stc_aoa", "stc_aoa_violation", "thrust_bounds",
    "gimbal", "glideslope", "max_time", "dynamics_defect", "interval_defects", "Dynamics6DoF",
    "ENERGY_SAMPLERS", "KERNELS", "sample_reverse", "sample_ula", "sample_mala", "sample_hmc", "ula_step",
    "mala_step", "hmc_step", "mcmc_step_sizes", "free_entries",
    "SamplerSettings", "sample_composed", "draw", "parse_spec", "build", "describe", "Composition",
    "ComposeError", "OPS", "LEAVES", "SHORTHANDS", "load_drag_model", "SHIPPED_DRAG_MODEL",
]
