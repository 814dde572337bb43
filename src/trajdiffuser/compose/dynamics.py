"""The dynamics as a constraint energy: every interval of a sample follows the 6-DoF equations
of motion (torch_dynamics.py) to a tolerance, added at sampling time."""

from __future__ import annotations

import torch

from ..torch_dynamics import DEFAULT_SUBSTEPS, Dynamics6DoF, interval_defects

__all__ = ["DEFAULT_SUBSTEPS", "Dynamics6DoF", "interval_defects", "dynamics_defect"]


def dynamics_defect(problem, tol: float = 0.0, substeps: int = DEFAULT_SUBSTEPS):
    """The dynamics as a constraint fn(z, t_f) -> |d_k| - tol, (N, 14 (K-1)): <= 0 where every
    interval follows the equations of motion to tol (physical units). Samples with t_f <= 0
    cannot be propagated; their intervals use |t_f| (the energy still pulls their states)."""
    from .constraints import Inequality

    f = Dynamics6DoF(problem)

    def g(z: torch.Tensor, t_f: torch.Tensor) -> torch.Tensor:
        return interval_defects(z, t_f.abs(), f, substeps).abs() - tol
    return Inequality(g, "dynamics")
