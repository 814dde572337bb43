"""The 3-DoF drag model as a partner of TrajDiffuser (paper Sec. "Including Drag using
Compositional Diffusion").

It is a diffusion model trained (`trajdiffuser train` on a `--dynamics drag3dof` store) on the
rows the drag model defines -- r, v, T -- in the scaled space of the TrajDiffuser it is
composed with (it shares that model's scaler), so that the product energy
E_model(x) + E_drag(x[r, v, T]) is a sum over one image; the drag model's gradient is zero on
q, omega, m and t_f, which only TrajDiffuser determines.

A TrajDiffuser whose states are simulated from its thrust (representation.py) holds no r or v
in its image: there the drag model reads the composed sample decoded to physical units and
encoded in its own scaled space (`drag_energy`), so its gradient reaches the thrust through
the simulation, and the states stay those of the 6-DoF dynamics (without drag).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..diffusion.checkpoint import ModelError, load_model
from ..models import SHIPPED_DRAG_MODEL

if TYPE_CHECKING:
    from ..diffusion import TrajDiffuser


def load_drag_model(model_dir: str | Path | None, partner) -> TrajDiffuser:
    """Load a drag model and check that it can be composed with `partner` (a TrajDiffuser)."""
    path = Path(model_dir) if model_dir is not None else SHIPPED_DRAG_MODEL
    drag = load_model(path)
    if drag.config.rows is None:
        raise ModelError(f"{path}: is a full trajectory model, not a drag model (trained on a drag3dof store)")
    if drag.K != partner.K:
        raise ModelError(f"{path}: has K = {drag.K} nodes, the model it is composed with K = {partner.K}")
    rows = list(drag.config.rows)  # the rows the drag model reads are the ones that must share a space
    if partner.scaler.vehicle is not None:  # no states in the partner's image: read through physical units
        return drag
    if not (np.allclose(drag.scaler.center[rows], partner.scaler.center[rows])
            and np.allclose(drag.scaler.scale[rows], partner.scaler.scale[rows])):
        raise ModelError(f"{path}: was trained in another model's scaled space; retrain it with "
                         f"`trajdiffuser train --scaler-from MODEL_DIR` for the model it is composed with")
    return drag


def drag_energy(drag: TrajDiffuser, partner: TrajDiffuser, n: int):
    """The drag model's energy on the partner's image (load_drag_model's pair): on the image
    itself where the two share a scaled space, else through physical units."""
    from .energy import ModelEnergy

    def through_physical_units(x):
        return drag.scaler.encode_differentiable(*partner.scaler.decode_differentiable(x))
    bridged = partner.scaler.vehicle is not None
    return ModelEnergy(drag, drag.condition(None, n), view=through_physical_units if bridged else None)
