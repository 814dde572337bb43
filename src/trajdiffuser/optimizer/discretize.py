"""First-order-hold discretization with time dilation (Szmuk & Acikmese 2018, Sec. III).

Normalized time tau in [0, 1], dx/dtau = sigma f(x, u) with sigma = t_f. Controls are linear
between nodes: u(tau) = lam_minus(tau) u_k + lam_plus(tau) u_{k+1}. Linearizing about the
reference gives, per interval k,

    x_{k+1} = A_k x_k + B_k u_k + C_k u_{k+1} + S_k sigma + z_k

Each of the K-1 intervals is integrated with fixed-step RK4 by the compiled kernels of
kernels.py (numba, built ahead of time by `make install` where it can be: aot.py; same
equations of motion as trajdiffuser.dynamics). Instead of the
inverse-STM formulation we integrate the sensitivities directly,

    Phi' = A Phi,   P_B' = A P_B + B lam_minus,   P_C' = A P_C + B lam_plus,   P_S' = A P_S + f,

and obtain z_k from the propagated end state: z_k = x_end - A_k x_k - B_k u_k - C_k u_{k+1} - S_k sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dynamics import Vehicle
from ..layout import CONTROL, N_CONTROL, N_STATE, STATE
from .aot import load_kernels
from .columns import COL_B, COL_C, COL_S

kernels = load_kernels()  # foh_discretize, foh_propagate: ahead-of-time build or numba JIT

DEFAULT_SUBSTEPS = 6  # RK4 steps per interval; see tests/test_discretize.py for the accuracy check


@dataclass(frozen=True)
class Discretization:
    A: np.ndarray  # (K-1, 14, 14)
    B: np.ndarray  # (K-1, 14, 3)
    C: np.ndarray  # (K-1, 14, 3)
    S: np.ndarray  # (K-1, 14)
    z: np.ndarray  # (K-1, 14)
    x_end: np.ndarray  # (K-1, 14): x_k propagated to the end of its interval
    defect: np.ndarray  # (K-1, 14): x_end - x_{k+1}, the nonlinear dynamics error of the reference


def _f64(a) -> np.ndarray:
    """C-contiguous float64, the one layout the kernels are compiled (and cached) for."""
    return np.ascontiguousarray(a, dtype=np.float64)


def _vehicle_args(veh: Vehicle) -> tuple:
    """The vehicle constants as the kernels take them."""
    return _f64(veh.g), float(veh.alpha_m), _f64(veh.r_T), _f64(veh.J), _f64(veh.J_inv)


def discretize(X: np.ndarray, U: np.ndarray, sigma: float, veh: Vehicle,
               substeps: int = DEFAULT_SUBSTEPS) -> Discretization:
    """Linearize and discretize about the reference X (14 x K), U (3 x K), sigma."""
    X, U = _f64(X), _f64(U)
    M, x_end, z = kernels.foh_discretize(X, U, float(sigma), int(substeps), *_vehicle_args(veh))
    # views of M = [Phi, P_B, P_C, P_S] (K-1, 14, 21), as before
    return Discretization(A=M[:, :, :N_STATE], B=M[:, :, COL_B:COL_B + N_CONTROL],
                          C=M[:, :, COL_C:COL_C + N_CONTROL], S=M[:, :, COL_S], z=z, x_end=x_end,
                          defect=x_end - X[:, 1:].T)


def propagate_intervals(X: np.ndarray, U: np.ndarray, sigma: float, veh: Vehicle,
                        substeps: int = DEFAULT_SUBSTEPS) -> np.ndarray:
    """Each node state propagated alone to the end of its interval (K-1, 14); no sensitivities."""
    X, U = _f64(X), _f64(U)
    return kernels.foh_propagate(X, U, float(sigma), int(substeps), *_vehicle_args(veh))


def rollout_states(X: np.ndarray, U: np.ndarray, sigma: float, veh: Vehicle,
                   substeps: int = DEFAULT_SUBSTEPS) -> np.ndarray:
    """The chain of interval propagations from node 0 plus residuals (14 x K): kernels.foh_rollout."""
    return kernels.foh_rollout(_f64(X), _f64(U), float(sigma), int(substeps), *_vehicle_args(veh))


def node_defects(z: np.ndarray, t_f: float, problem) -> np.ndarray:
    """(K-1, 14) dynamics errors of a trajectory z (17 x K) over its own t_f: node k+1 minus
    node k propagated under the first-order-hold thrust (d_k = x_{k+1} - F(x_k, u_k, u_{k+1}));
    NaN where it cannot be propagated (t_f not positive, non-finite entries)."""
    K = z.shape[1]
    if not (np.isfinite(t_f) and t_f > 0 and np.all(np.isfinite(z))):
        return np.full((K - 1, N_STATE), np.nan)
    x = z[STATE]
    end = propagate_intervals(x, z[CONTROL], float(t_f), Vehicle.from_problem(problem))
    return x[:, 1:].T - end
