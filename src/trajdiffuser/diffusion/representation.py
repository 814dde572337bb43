"""What the network sees: the trajectory as a scaled 18 x K image, the problem as a condition.

Image rows 0..16 are the paper's 17 x K matrix (layout.py: r, v, q, omega, m, T); row 17 holds
t_f, repeated at every node so that both U-Nets treat it like any other row (the sampled t_f
is the row's mean). Every entry is scaled robustly, by its median and interquartile range over
the training split (the paper's choice, scikit-learn's RobustScaler: optimizer outputs have
outliers); entries that never vary (the final position, say) get scale 1, as RobustScaler
gives them, and no scale is below MIN_SCALE.

Conditioning on a problem (beyond the paper):
  * boundary conditions are inpainted: the known entries (node 0: the whole initial state;
    node K-1: r = 0, v = v_f, q = identity, omega = 0, and thrust along body e1) are set to
    their scaled values after every reverse step, so node 0 equals the initial state exactly;
  * the vehicle limits (m_dry, T_min, T_max, delta_max) enter the network as a vector, with a
    flag that is 0 when the condition is dropped (unconditional sampling, as in the paper);
    networks made with NetConfig.cond_state also get the initial state there (scaled as node 0
    of the image), a global input the whole trajectory can follow.

The angular rate as the integral of the torque (a scaler with `rate_map`, `train
--omega-from-torque`): domega/dt = J^-1 (r_T x T - omega x J omega), and under the
first-order-hold thrust the torque term integrates exactly to dt J^-1 r_T x (T_k + T_k+1) / 2
over an interval. So the omega rows of nodes 1..K-1 hold omega's residual to that integral,
not omega: omega_k+1 = omega_k + dt A (T_k + T_k+1) / 2 + residual_k, A = J^-1 [r_T]x. For
an inertia with J omega parallel to omega (this vehicle: J = 0.01 I) the residual is zero to
1e-8 in the optimizer's solutions, so the network no longer has to reproduce the coupling of
thrust and rate to 0.1 % of the rate's change (docs/journal.md, session 17): the residual
entries are fixed at zero (`derived`), inpainted in every draw, conditioned or not. Node K-1's
rate is the final condition, omega = 0: what the chain of node K-2 misses of it is the last
interval's defect.

The states as the simulation of the thrust (a scaler with `vehicle`, `train
--states-from-thrust`): the state rows of nodes 1..K-2, and the mass of node K-1, hold the
residual of each node to its predecessor propagated over the interval by the equations of
motion (x_k+1 - F(x_k, u_k, u_k+1), the sample metrics' own propagation), zero to 1e-6 in the
optimizer's solutions; they are fixed at zero (`derived`) like the rate's residuals above. A
draw is then its thrust, t_f and node 0, and its states are their simulation from node 0
(torch_dynamics.rollout): every interval follows the dynamics but the last, which holds what
the simulation misses of the final conditions (node K-1's r, v, q, omega, inpainted). The
network no longer has to reproduce any integral of its own thrust (docs/journal.md, session
20: the attitude's double integral of the torque was the defect it could not learn).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from ..layout import M_ROW, N_ROWS, N_STATE, OMEGA, Q, R, V
from ..layout import T as T_ROWS
from ..problem import Problem

N_CHANNELS = N_ROWS + 1  # 17 trajectory rows + the t_f row
TF_ROW = N_ROWS
LIMIT_FIELDS = ("m_dry", "T_min", "T_max", "delta_max_deg")
N_COND = len(LIMIT_FIELDS) + 1  # the scaled limits and a "condition present" flag
N_COND_STATE = N_STATE + 1  # then, where the network takes it (NetConfig.cond_state), the scaled initial state and its flag
# Floor on every entry's scale (non-dimensional units). Entries that are almost constant in
# the data (the roll rate omega_1 ~ 1e-15, say) would otherwise be scaled by ~1e15 and turn
# round-off into huge network inputs.
MIN_SCALE = 0.02
# x0 predictions are clipped to the central BOUNDS_QUANTILE range of the training data, widened
# by BOUNDS_MARGIN of it (improved-diffusion's clip_denoised): at high noise x0 = (x - sqrt(1-ab)
# eps) / sqrt(ab) amplifies noise-prediction errors, and a rare outlier (a quaternion sign flip
# is ~100 in scaled units) must not set the box.
BOUNDS_QUANTILE = (0.5, 99.5)  # percent
BOUNDS_MARGIN = 0.1
# the largest residual of the rate to the torque integral (non-dimensional rate) on the data that
# lets the representation fix it at zero (the optimizer's solutions of this vehicle: 2e-8)
RESIDUAL_TOLERANCE = 1e-6
# the largest residual of a node to its propagated predecessor on the data that lets the states
# be simulated instead of drawn (the optimizer's solutions: 1e-6, its convergence tolerance)
STATE_RESIDUAL_TOLERANCE = 1e-5


@dataclass(frozen=True)
class TrajectoryScaler:
    """Per-entry robust scaling of the 18 x K image and of the limit vector."""

    center: np.ndarray  # (18, K)
    scale: np.ndarray  # (18, K)
    limit_center: np.ndarray  # (4,)
    limit_scale: np.ndarray  # (4,)
    lo: np.ndarray  # (18, K) scaled-space bounds of the training data (central 99 %, widened):
    hi: np.ndarray  # (18, K) samplers clip their x0 predictions to [lo, hi]
    # (3, 3) J^-1 [r_T]x: the omega rows of nodes 1..K-1 hold the rate's residual to the
    # integral of the torque (module docstring); None: they hold omega
    rate_map: np.ndarray | None = None
    # (16,) the vehicle constants of torch_dynamics.Dynamics6DoF (g, alpha_m, r_T, J): the
    # states after node 0 are the simulation of the thrust (module docstring); None: drawn
    vehicle: np.ndarray | None = None

    @property
    def K(self) -> int:
        return self.center.shape[1]

    @classmethod
    def fit(cls, z: np.ndarray, t_f: np.ndarray, limits: np.ndarray) -> "TrajectoryScaler":
        center, scale, lo, hi = _fit_image(z, t_f)
        lim_center, lim_scale = robust_center_scale(np.asarray(limits, dtype=np.float64))
        return cls(center, scale, lim_center, np.maximum(lim_scale, MIN_SCALE), lo, hi)

    def with_rate_map(self, z: np.ndarray, t_f: np.ndarray, rate_map: np.ndarray) -> "TrajectoryScaler":
        """This scaled space with the omega rows of nodes 1..K-1 holding the rate's residuals to
        the torque integral (rate_map, module docstring), which must be zero on (z, t_f); every
        other entry as it was, so a network trained here can be fine-tuned into it."""
        if self.rate_map is not None:
            raise ValueError("the omega rows already hold residuals to the torque integral")
        if self.vehicle is not None:
            raise ValueError("the states are already the simulation of the thrust")
        worst = float(np.nanmax(np.abs(rates_to_residuals(z, t_f, rate_map)[:, OMEGA, 1:]), initial=0.0))
        if worst > RESIDUAL_TOLERANCE:
            raise ValueError(f"the rate is not the integral of the torque on these trajectories (residual up to "
                             f"{worst:.2g}: a gyroscopic term, J omega not parallel to omega); keep omega")
        derived = np.zeros_like(self.center, dtype=bool)
        derived[OMEGA, 1:] = True
        # the residuals are zero: scaled by 1 about 0, and clipped there
        return TrajectoryScaler(np.where(derived, 0.0, self.center), np.where(derived, 1.0, self.scale),
                                self.limit_center, self.limit_scale, np.where(derived, 0.0, self.lo),
                                np.where(derived, 0.0, self.hi), np.asarray(rate_map, dtype=np.float64))

    def with_simulated_states(self, z: np.ndarray, t_f: np.ndarray, vehicle: np.ndarray) -> "TrajectoryScaler":
        """This scaled space with the states after node 0 simulated from the thrust (module
        docstring; vehicle: Dynamics6DoF.constants()), which (z, t_f) must follow to
        STATE_RESIDUAL_TOLERANCE; every other entry as it was (a rate-map scaler's omega rows
        included: they are simulated too), so a network trained here can be fine-tuned into it."""
        if self.vehicle is not None:
            raise ValueError("the states are already the simulation of the thrust")
        vehicle = np.asarray(vehicle, dtype=np.float64)
        residual = _state_residuals(np.asarray(z, float), np.asarray(t_f, float), vehicle)
        derived = _simulated(self.K)
        worst = float(np.nanmax(np.abs(residual[:, derived[:N_ROWS]]), initial=0.0))
        if worst > STATE_RESIDUAL_TOLERANCE:
            raise ValueError(f"these trajectories do not follow the equations of motion of their vehicle (a node "
                             f"differs from its propagated predecessor by up to {worst:.2g}); keep the states drawn")
        return TrajectoryScaler(np.where(derived, 0.0, self.center), np.where(derived, 1.0, self.scale),
                                self.limit_center, self.limit_scale, np.where(derived, 0.0, self.lo),
                                np.where(derived, 0.0, self.hi), vehicle=vehicle)

    def derived(self) -> np.ndarray:
        """(18, K) bool: the entries this representation fixes whatever the problem (the rate's
        residuals to the torque integral, or the states' to their simulation: zero), inpainted
        in every draw and in no loss."""
        if self.vehicle is not None:
            return _simulated(self.K)
        mask = np.zeros(self.center.shape, dtype=bool)
        if self.rate_map is not None:
            mask[OMEGA, 1:] = True
        return mask

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"scaler.center": self.center, "scaler.scale": self.scale,
                  "scaler.limit_center": self.limit_center, "scaler.limit_scale": self.limit_scale,
                  "scaler.lo": self.lo, "scaler.hi": self.hi}
        if self.rate_map is not None:
            arrays["scaler.rate_map"] = self.rate_map
        if self.vehicle is not None:
            arrays["scaler.vehicle"] = self.vehicle
        return arrays

    def to_tensors(self) -> dict[str, torch.Tensor]:
        """to_arrays as float64 tensors: what a weights file holds ("scaler.*")."""
        return {k: torch.as_tensor(v, dtype=torch.float64) for k, v in self.to_arrays().items()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> "TrajectoryScaler":
        """The scaler of a weights file's "scaler.*" tensors (other keys are ignored)."""
        return cls.from_arrays({k: v.numpy() for k, v in tensors.items() if k.startswith("scaler.")})

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "TrajectoryScaler":
        optional = {k: np.asarray(arrays[f"scaler.{k}"], dtype=np.float64)
                    for k in ("rate_map", "vehicle") if f"scaler.{k}" in arrays}
        return cls(*(np.asarray(arrays[f"scaler.{k}"], dtype=np.float64)
                     for k in ("center", "scale", "limit_center", "limit_scale", "lo", "hi")), **optional)

    def sha256(self) -> str:
        """The identity of this scaled space: the SHA-256 of the float64 arrays, by name (a
        student is bound to it, student.py; model.json records it)."""
        import hashlib

        digest = hashlib.sha256()
        for name, array in sorted(self.to_arrays().items()):
            digest.update(name.encode() + np.ascontiguousarray(array, dtype=np.float64).tobytes())
        return digest.hexdigest()

    def clip_x0(self):
        """The clamp samplers apply to their x0 predictions (scaled space)."""
        lo = torch.as_tensor(self.lo, dtype=torch.float32)
        hi = torch.as_tensor(self.hi, dtype=torch.float32)
        return lambda x0: torch.maximum(torch.minimum(x0, hi.to(x0)), lo.to(x0))

    # --- trajectories ------------------------------------------------------------------
    def encode(self, z: np.ndarray, t_f: np.ndarray) -> torch.Tensor:
        """Physical (N, 17, K), (N,) -> scaled images (N, 18, K), float32."""
        if self.rate_map is not None:
            z = rates_to_residuals(z, t_f, self.rate_map)
        if self.vehicle is not None:
            z = _state_residuals(np.asarray(z, float), np.asarray(t_f, float), self.vehicle)
        img = np.concatenate([z, np.repeat(np.asarray(t_f, float).reshape(-1, 1, 1), self.K, axis=2)], axis=1)
        return torch.as_tensor((img - self.center) / self.scale, dtype=torch.float32)

    def encode_differentiable(self, z: torch.Tensor, t_f: torch.Tensor) -> torch.Tensor:
        """`encode` in torch, keeping the autograd graph (a model read through physical units,
        compose/drag.py); not for a space whose states are simulated."""
        if self.vehicle is not None:
            raise ValueError("encode_differentiable is not for a scaled space whose states are simulated")
        if self.rate_map is not None:
            z = _rate_residuals(z, t_f, torch.as_tensor(self.rate_map, dtype=z.dtype, device=z.device))
        img = torch.cat([z, t_f.reshape(-1, 1, 1).expand(-1, 1, self.K)], dim=1)
        return (img - torch.as_tensor(self.center, dtype=z.dtype, device=z.device)) \
            / torch.as_tensor(self.scale, dtype=z.dtype, device=z.device)

    def decode_differentiable(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled images (N, 18, K) -> physical z (N, 17, K) and t_f (N,) in x's dtype and
        device, keeping the autograd graph (for losses and energies in physical units)."""
        img = x * torch.as_tensor(self.scale, dtype=x.dtype, device=x.device) \
            + torch.as_tensor(self.center, dtype=x.dtype, device=x.device)
        z, t_f = img[:, :N_ROWS, :], img[:, TF_ROW, :].mean(dim=1)
        if self.rate_map is not None:
            z = residuals_to_rates(z, t_f, torch.as_tensor(self.rate_map, dtype=x.dtype, device=x.device))
        if self.vehicle is not None:
            z = simulate_states(z, t_f, self.vehicle)
        return z, t_f

    def decode(self, x: torch.Tensor, problem: Problem | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Scaled images (N, 18, K) -> physical z (N, 17, K) and t_f (N,), float64; with the
        problem they were drawn for, its boundary values written exactly (they are inpainted
        already: this removes the float32 round-off of scaling) before the derived entries are
        reconstructed, so that a simulation starts from the exact initial state."""
        img = x.detach().cpu().double().numpy() * self.scale + self.center
        z, t_f = img[:, :N_ROWS, :], img[:, TF_ROW, :].mean(axis=1)
        if problem is not None:
            impose_boundary(z, problem)
        if self.rate_map is not None:
            z = residuals_to_rates(torch.as_tensor(z), torch.as_tensor(t_f), torch.as_tensor(self.rate_map)).numpy()
        if self.vehicle is not None:
            with torch.no_grad():
                z = simulate_states(torch.as_tensor(z), torch.as_tensor(t_f), self.vehicle).numpy()
        return z, t_f

    # --- conditions --------------------------------------------------------------------
    def condition(self, limits: np.ndarray, present: np.ndarray | None = None,
                  initial_states: np.ndarray | None = None, state_present: np.ndarray | None = None) -> torch.Tensor:
        """(N, 4) physical limits -> (N, 5) network input [limits, flag]; with (N, 14) physical
        initial states -> (N, 20) [limits, flag, x0, state flag], x0 scaled like node 0 of the
        image. Rows with present = False are zeroed (the unconditional input), rows with
        state_present = False keep the limits only (a vehicle-only condition)."""
        limits = np.atleast_2d(np.asarray(limits, dtype=np.float64))
        present = np.ones(len(limits), bool) if present is None else np.asarray(present, bool)
        parts = [(limits - self.limit_center) / self.limit_scale, np.ones((len(limits), 1))]
        if initial_states is not None:
            state = np.ones(len(limits), bool) if state_present is None else np.asarray(state_present, bool)
            scaled = (np.atleast_2d(initial_states) - self.center[:N_STATE, 0]) / self.scale[:N_STATE, 0]
            parts.append(np.concatenate([scaled, np.ones((len(limits), 1))], axis=1) * state[:, None])
        out = np.concatenate(parts, axis=1) * present[:, None]
        return torch.as_tensor(out, dtype=torch.float32)

    def boundary(self, problems: Sequence[Problem]) -> tuple[torch.Tensor, torch.Tensor]:
        """Inpainting mask (18, K) bool and the scaled known values (N, 18, K): the boundary
        conditions and the entries the representation fixes (derived)."""
        K = self.K
        derived = self.derived()
        final = boundary_mask(K)[:, K - 1]
        mask = boundary_mask(K) | derived
        values = np.zeros((len(problems), N_CHANNELS, K))
        for i, p in enumerate(problems):
            values[i, :, :] = self.center  # scaled value 0 where unknown
            values[i][derived] = 0.0  # a residual the representation fixes: zero
            values[i, :N_STATE, 0] = p.x0
            values[i, :, K - 1][final] = final_values(p)
        scaled = (values - self.center) / self.scale
        return torch.as_tensor(mask), torch.as_tensor(scaled, dtype=torch.float32)


def _fit_image(z: np.ndarray, t_f: np.ndarray):
    """center, scale, lo, hi (18, K) of the images of (z, t_f): robust per entry, floored at
    MIN_SCALE, the bounds the central BOUNDS_QUANTILE widened by BOUNDS_MARGIN."""
    n, rows, K = z.shape
    flat = np.concatenate([z.reshape(n, rows * K), np.asarray(t_f, float).reshape(n, 1)], axis=1)
    flat_center, flat_scale = robust_center_scale(flat)
    center = np.vstack([flat_center[:-1].reshape(rows, K), np.full((1, K), flat_center[-1])])
    scale = np.maximum(np.vstack([flat_scale[:-1].reshape(rows, K), np.full((1, K), flat_scale[-1])]), MIN_SCALE)
    img = (np.concatenate([z, np.repeat(np.asarray(t_f, float).reshape(-1, 1, 1), K, axis=2)], axis=1) - center) / scale
    lo, hi = np.percentile(img, BOUNDS_QUANTILE, axis=0)
    margin = BOUNDS_MARGIN * (hi - lo) + 1e-3
    return center, scale, lo - margin, hi + margin


def rate_map_of(problem: Problem) -> np.ndarray:
    """A = J^-1 [r_T]x of the problem's vehicle: the rate change per unit body thrust and time
    without the gyroscopic term (exact where J omega is parallel to omega)."""
    from ..dynamics import Vehicle, skew

    vehicle = Vehicle.from_problem(problem)
    return vehicle.J_inv @ skew(vehicle.r_T)


def _torque_increments(T: torch.Tensor, t_f: torch.Tensor, rate_map: torch.Tensor) -> torch.Tensor:
    """(N, 3, K-1): dt A (T_k + T_k+1) / 2 per interval."""
    K = T.shape[-1]
    mean_thrust = (T[..., :-1] + T[..., 1:]) / 2
    dt = (t_f / (K - 1)).reshape(-1, 1, 1)
    return dt * torch.einsum("ij,njk->nik", rate_map, mean_thrust)


def rates_to_residuals(z: np.ndarray, t_f: np.ndarray, rate_map: np.ndarray) -> np.ndarray:
    """Physical (N, 17, K) -> the same with omega at nodes 1..K-1 replaced by its residual to
    the torque integral (module docstring); NaN rows stay NaN."""
    return _rate_residuals(torch.tensor(z, dtype=torch.float64), torch.tensor(t_f, dtype=torch.float64),
                           torch.as_tensor(rate_map, dtype=torch.float64)).numpy()


def _rate_residuals(z: torch.Tensor, t_f: torch.Tensor, rate_map: torch.Tensor) -> torch.Tensor:
    """rates_to_residuals in torch, differentiable (encode's and encode_differentiable's rule)."""
    steps = _torque_increments(z[:, T_ROWS, :], t_f, rate_map)
    omega = torch.cat([z[:, OMEGA, :1], z[:, OMEGA, 1:] - z[:, OMEGA, :-1] - steps], dim=2)
    return torch.cat([z[:, :OMEGA.start], omega, z[:, OMEGA.stop:]], dim=1)


def residuals_to_rates(z: torch.Tensor, t_f: torch.Tensor, rate_map: torch.Tensor) -> torch.Tensor:
    """The inverse of rates_to_residuals, differentiable: omega_k = omega_0 + the sum of the
    torque increments and residuals before k, and omega_K-1 = 0 (the final condition)."""
    steps = _torque_increments(z[:, T_ROWS, :], t_f, rate_map) + z[:, OMEGA, 1:]
    omega = torch.cat([z[:, OMEGA, :1], z[:, OMEGA, :1] + torch.cumsum(steps, dim=2)], dim=2)
    omega = torch.cat([omega[..., :-1], torch.zeros_like(omega[..., -1:])], dim=2)
    return torch.cat([z[:, :OMEGA.start], omega, z[:, OMEGA.stop:]], dim=1)


def _simulated(K: int) -> np.ndarray:
    """(18, K) bool: the entries that hold a state's residual to its simulation (module
    docstring): every state row of nodes 1..K-2, and the mass of node K-1 (free at the end)."""
    mask = np.zeros((N_CHANNELS, K), dtype=bool)
    mask[:N_STATE, 1:K - 1] = True
    mask[M_ROW, K - 1] = True
    return mask


def _state_residuals(z: np.ndarray, t_f: np.ndarray, vehicle: np.ndarray) -> np.ndarray:
    """Physical (N, 17, K) -> the same with the simulated entries (_simulated) replaced by the
    residuals x_k+1 - F(x_k, u_k, u_k+1) (torch_dynamics.residuals); NaN rows stay NaN."""
    from ..optimizer.discretize import DEFAULT_SUBSTEPS
    from ..torch_dynamics import Dynamics6DoF, residuals

    with torch.no_grad():
        return residuals(torch.tensor(z, dtype=torch.float64), torch.tensor(t_f, dtype=torch.float64),
                         Dynamics6DoF.from_constants(vehicle), DEFAULT_SUBSTEPS).numpy()


def simulate_states(z: torch.Tensor, t_f: torch.Tensor, vehicle: np.ndarray) -> torch.Tensor:
    """The inverse of _state_residuals, differentiable (torch_dynamics.rollout), with the RK4
    steps of the sample metrics and the optimizer's check (optimizer/discretize.py), so that a
    simulated interval has no defect by their measure."""
    from ..optimizer.discretize import DEFAULT_SUBSTEPS
    from ..torch_dynamics import Dynamics6DoF, rollout

    return rollout(z, t_f, Dynamics6DoF.from_constants(vehicle), DEFAULT_SUBSTEPS)


def robust_center_scale(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of x (n, d): the median and the interquartile range (25-75 %, linear
    interpolation), with a zero range read as 1, which is what scikit-learn's RobustScaler
    fits with its defaults (without its 51 MB and 1.3 s import)."""
    q25, median, q75 = np.percentile(x, (25.0, 50.0, 75.0), axis=0)
    iqr = q75 - q25
    return median, np.where(iqr == 0.0, 1.0, iqr)


def limits_of(problems: Sequence[Problem]) -> np.ndarray:
    return np.array([[getattr(p, f) for f in LIMIT_FIELDS] for p in problems], dtype=np.float64)


def condition_of(scaler: TrajectoryScaler, problems: Sequence[Problem], cond_state: bool,
                 boundary: bool = True) -> torch.Tensor:
    """The network input conditioning on `problems`: (N, 5), or (N, 20) with cond_state, whose
    state part is left out (zeros) when `boundary` is False (the vehicle's limits only)."""
    states = np.array([p.x0 for p in problems], dtype=np.float64) if cond_state else None
    return scaler.condition(limits_of(problems), initial_states=states,
                            state_present=np.full(len(problems), bool(boundary)))


def boundary_mask(K: int) -> np.ndarray:
    """Entries fixed by the boundary conditions (paper Eq. boundary_conditions2)."""
    mask = np.zeros((N_CHANNELS, K), dtype=bool)
    mask[:N_STATE, 0] = True  # r0, v0, q0, omega0, m_wet
    for rows in (R, V, Q, OMEGA):
        mask[rows, K - 1] = True
    mask[15:17, K - 1] = True  # final thrust along body e1: T_2 = T_3 = 0
    return mask


def impose_boundary(z: np.ndarray, problem: Problem) -> None:
    """Write the boundary values into physical trajectories (N, 17, K) exactly, in place."""
    K = z.shape[2]
    mask = boundary_mask(K)[:N_ROWS]
    z[:, :N_STATE, 0] = problem.x0
    z[:, mask[:, K - 1], K - 1] = final_values(problem)


def final_values(problem: Problem) -> np.ndarray:
    """The known node K-1 entries in mask order: r = 0, v = v_f, q = (1,0,0,0), omega = 0, T_2 = T_3 = 0."""
    return np.concatenate([np.zeros(3), np.asarray(problem.v_f, float), np.asarray(problem.q_f, float),
                           np.zeros(3), np.zeros(2)])
