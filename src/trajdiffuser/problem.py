"""Landing-problem parameters: a typed, validated, immutable definition and its JSON form,
and the paper's sampling distribution (Table "sampled").

All quantities are non-dimensional, as in the paper (Table "algorithm_settings").
The inertial frame has its first axis up ("up, 2, 3"); gravity is g = -e1.

Attitude is the scalar-first unit quaternion q_{B<-I} of Szmuk & Acikmese (2018): its
rotation matrix C_{B<-I}(q) maps inertial vectors into the body frame, and the body's
thrust axis is body e1.

Euler convention of the sampler: intrinsic rotations (psi, theta, phi) about body axes
1 (up when level), then the new 2, then the new 3:  q = q_e1(psi) * q_e2(theta) * q_e3(phi)
(Hamilton product; q_a(x) = (cos x/2, sin x/2 * a)). The paper's "euler to q (0, U, U)"
is psi = 0 (no roll about the up axis), theta, phi ~ U[-30, 30] deg.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .checks import is_int
from .errors import ProblemError, UserError, excerpt

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

QUATERNION_NORM_TOL = 1e-6  # |q| must be 1 within this


# Nodes: the paper flies K = 20; flight formulations use 20-50. The subproblem grows with K
# (K = 200: ~3,400 variables, seconds per solve), so a larger K is a mistake, not a mission.
MAX_K = 200


@dataclass(frozen=True)
class StcAoa:
    """Velocity-triggered angle-of-attack state-triggered constraint (Szmuk et al. 2019).

    When |v| > V_alpha the angle between -v and the body thrust axis e1 is at most alpha_max.
    """

    V_alpha: float = 2.0  # trigger speed [-]
    alpha_max_deg: float = 10.0  # maximum angle of attack when triggered [deg]

    def __post_init__(self) -> None:
        _check_finite("stc_aoa.V_alpha", self.V_alpha)
        _check_finite("stc_aoa.alpha_max_deg", self.alpha_max_deg)
        if self.V_alpha <= 0:
            raise ProblemError("stc_aoa.V_alpha", self.V_alpha, "must be > 0")
        if not 0.0 < self.alpha_max_deg < 90.0:
            raise ProblemError("stc_aoa.alpha_max_deg", self.alpha_max_deg, "must be in (0, 90) deg")


@dataclass(frozen=True)
class Problem:
    """Minimum-time 6-DoF powered-descent problem (paper Eqs. cost .. control_constraints1)."""

    # --- boundary values ---
    r0: Vec3  # initial position, inertial (up, 2, 3) [-]
    v0: Vec3  # initial velocity, inertial [-]
    q0: Quat  # initial attitude q_{B<-I}, scalar first, unit norm [-]
    omega0: Vec3  # initial angular velocity, body frame [rad/s]
    m_wet: float  # initial (wet) mass, m(0) [-]
    # --- vehicle limits ---
    m_dry: float  # dry mass: m(t) >= m_dry [-]
    T_min: float  # minimum thrust magnitude, > 0 [-]
    T_max: float  # maximum thrust magnitude [-]
    delta_max_deg: float  # maximum gimbal angle between thrust and body e1, (0, 90] [deg]
    # --- final conditions (r_f = 0, q_f = identity, omega_f = 0 are fixed) ---
    v_f: Vec3 = (-0.1, 0.0, 0.0)  # final velocity, inertial [-]
    # --- discretization ---
    K: int = 20  # number of temporal nodes
    t_f_guess: float = 3.0  # final-time guess for the cold start [-]
    # --- constants (paper Table algorithm_settings) ---
    g: Vec3 = (-1.0, 0.0, 0.0)  # gravity, inertial [-]
    alpha_m: float = 0.01  # fuel consumption rate: dm/dt = -alpha_m |T| [-]
    r_T_B: Vec3 = (-0.01, 0.0, 0.0)  # thrust application point from the centre of mass, body [-]
    J_B: tuple[Vec3, Vec3, Vec3] = ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.01))  # inertia, body [-]
    # --- optional constraints (None = off: the paper's problem) ---
    stc_aoa: StcAoa | None = None  # velocity-triggered angle-of-attack constraint
    # mission constraints of flight formulations (Szmuk & Acikmese 2018), at every node:
    glideslope_deg: float | None = None  # gamma_gs in (0, 90): tan(gamma_gs) |(r_2, r_3)| <= r_1 [deg]
    tilt_max_deg: float | None = None  # theta_max in (0, 180]: angle(body e1, up) <= theta_max [deg]
    omega_max_deg: float | None = None  # > 0: |omega| <= omega_max [deg per unit time; omega0 is rad]

    def __post_init__(self) -> None:
        for name in ("r0", "v0", "omega0", "v_f", "g", "r_T_B"):
            object.__setattr__(self, name, _vector(name, getattr(self, name), 3))
        object.__setattr__(self, "q0", _vector("q0", self.q0, 4))
        object.__setattr__(self, "J_B", _inertia(self.J_B))
        for name in ("m_wet", "m_dry", "T_min", "T_max", "delta_max_deg", "t_f_guess", "alpha_m"):
            _check_finite(name, getattr(self, name))
            object.__setattr__(self, name, float(getattr(self, name)))
        qn = math.sqrt(sum(c * c for c in self.q0))
        if abs(qn - 1.0) > QUATERNION_NORM_TOL:
            raise ProblemError("q0", list(self.q0), f"must be a unit quaternion (|q0| = {qn:.9g}, tolerance {QUATERNION_NORM_TOL:g})")
        if self.m_dry <= 0:
            raise ProblemError("m_dry", self.m_dry, "must be > 0")
        if self.m_dry >= self.m_wet:
            raise ProblemError("m_dry", self.m_dry, f"must be < m_wet = {self.m_wet:g}")
        if self.T_min <= 0:
            raise ProblemError("T_min", self.T_min, "must be > 0 (the engine stays on)")
        if self.T_min > self.T_max:
            raise ProblemError("T_min", self.T_min, f"must be <= T_max = {self.T_max:g}")
        if not 0.0 < self.delta_max_deg <= 90.0:
            raise ProblemError("delta_max_deg", self.delta_max_deg, "must be in (0, 90] deg")
        if isinstance(self.K, bool) or not isinstance(self.K, (int, np.integer)) or int(self.K) != self.K:
            raise ProblemError("K", self.K, f"must be an integer in [3, {MAX_K}]")
        object.__setattr__(self, "K", int(self.K))
        if not 3 <= self.K <= MAX_K:
            raise ProblemError("K", self.K, f"must be an integer in [3, {MAX_K}]")
        if self.t_f_guess <= 0:
            raise ProblemError("t_f_guess", self.t_f_guess, "must be > 0")
        if self.alpha_m < 0:
            raise ProblemError("alpha_m", self.alpha_m, "must be >= 0")
        if float(np.linalg.norm(self.g)) == 0.0:
            raise ProblemError("g", list(self.g), "must be non-zero")
        if isinstance(self.stc_aoa, Mapping):
            object.__setattr__(self, "stc_aoa", _stc_from_dict(self.stc_aoa))
        for name, low, high, closed_high in (("glideslope_deg", 0.0, 90.0, False), ("tilt_max_deg", 0.0, 180.0, True),
                                             ("omega_max_deg", 0.0, math.inf, False)):
            value = getattr(self, name)
            if value is None:
                continue
            _check_finite(name, value)
            value = float(value)
            inside = low < value and (value <= high if closed_high else value < high)
            if not inside:
                bracket = "]" if closed_high else ")"
                raise ProblemError(name, value, f"must be in ({low:g}, {high:g}{bracket} deg" if high < math.inf
                                   else "must be > 0 deg per unit time")
            object.__setattr__(self, name, value)

    # --- derived quantities ---
    @property
    def thrust_to_weight(self) -> float:
        """Maximum thrust-to-weight ratio at ignition, T_max / (m_wet |g|)."""
        return self.T_max / (self.m_wet * float(np.linalg.norm(self.g)))

    @property
    def mission_constraints(self) -> tuple[str, ...]:
        """The optional mission constraints this problem sets (glide slope, tilt, rate)."""
        return tuple(name for name in ("glideslope_deg", "tilt_max_deg", "omega_max_deg")
                     if getattr(self, name) is not None)

    @property
    def q_f(self) -> Quat:
        return (1.0, 0.0, 0.0, 0.0)

    @property
    def x0(self) -> np.ndarray:
        """Initial state in the layout's order r, v, q, omega, m."""
        return np.array([*self.r0, *self.v0, *self.q0, *self.omega0, self.m_wet])

    @property
    def x_f(self) -> np.ndarray:
        """Final state r, v, q, omega (mass is free at the end: NaN)."""
        return np.array([0.0, 0.0, 0.0, *self.v_f, *self.q_f, 0.0, 0.0, 0.0, np.nan])

    def infeasibility_reason(self) -> str | None:
        """A reason this problem is infeasible before any solve, or None if none is known
        (the necessary conditions of feasibility.py)."""
        from .feasibility import infeasibility_reason

        return infeasibility_reason(self)

    def replace(self, **changes: Any) -> "Problem":
        return dataclasses.replace(self, **changes)

    # --- JSON ---
    def to_dict(self) -> dict[str, Any]:
        d = {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}
        d["stc_aoa"] = None if self.stc_aoa is None else dataclasses.asdict(self.stc_aoa)
        return d

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Problem":
        if not isinstance(data, Mapping):
            raise ProblemError("<root>", type(data).__name__, "must be a JSON object")
        allowed = [f.name for f in dataclasses.fields(cls)]
        for key in data:
            if key not in allowed:
                near = difflib.get_close_matches(str(key)[:100], allowed, n=1)
                hint = f"; did you mean '{near[0]}'?" if near else ""
                raise ProblemError(excerpt(str(key)).strip("'"), data[key], f"is not a known field{hint} (allowed: {', '.join(allowed)})")
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        missing = [k for k in required if k not in data]
        if missing:
            raise ProblemError(missing[0], None, f"is required (missing: {', '.join(missing)})")
        kwargs = dict(data)
        if kwargs.get("stc_aoa") is not None:
            kwargs["stc_aoa"] = _stc_from_dict(kwargs["stc_aoa"])
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str, where: str = "problem file") -> "Problem":
        from .jsonio import loads_user_json

        return cls.from_dict(loads_user_json(text, where))

    @classmethod
    def load(cls, path: str | Path) -> "Problem":
        from .jsonio import read_text_file

        return cls.from_json(read_text_file(path, "problem file"), where=str(path))


# ---------------------------------------------------------------------------------------
# The paper's sampling distribution (Table "sampled")
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Distribution:
    """Uniform ranges of the paper's Table "sampled" (non-dimensional; angles in degrees)."""

    r_up: tuple[float, float] = (1.0, 4.0)
    r_lateral: tuple[float, float] = (-2.0, 2.0)
    v_up: tuple[float, float] = (-1.0, -0.5)
    v_lateral: tuple[float, float] = (-0.5, -0.2)
    tilt_deg: tuple[float, float] = (-30.0, 30.0)  # Euler theta and phi
    omega_lateral_deg: tuple[float, float] = (-20.0, 20.0)  # body rates about axes 2, 3 [deg/s]
    m_wet: tuple[float, float] = (2.0, 5.0)
    m_dry: tuple[float, float] = (0.1, 2.0)
    delta_max_deg: tuple[float, float] = (10.0, 90.0)
    T_max: tuple[float, float] = (3.0, 10.0)
    T_min: tuple[float, float] = (0.01, 1.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            try:
                lo, hi = (float(x) for x in value)
            except (TypeError, ValueError):
                raise UserError(f"distribution field '{f.name}' = {excerpt(value)}: must be a range [low, high]") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise UserError(f"distribution field '{f.name}' = {[lo, hi]}: must be finite with low <= high")
            object.__setattr__(self, f.name, (lo, hi))
        # ranges whose every draw must make a valid problem (Problem's own checks, per field)
        for name, rule, ok in (("r_up", "low > 0 (start above the ground)", self.r_up[0] > 0),
                               ("m_dry", "low > 0", self.m_dry[0] > 0),
                               ("m_dry", f"high <= m_wet low = {self.m_wet[0]:g}", self.m_dry[1] <= self.m_wet[0]),
                               ("T_min", "low > 0 (the engine stays on)", self.T_min[0] > 0),
                               ("T_min", f"high <= T_max low = {self.T_max[0]:g}", self.T_min[1] <= self.T_max[0]),
                               ("delta_max_deg", "within (0, 90]",
                                0 < self.delta_max_deg[0] and self.delta_max_deg[1] <= 90)):
            if not ok:
                raise UserError(f"distribution field '{name}' = {list(getattr(self, name))}: must have {rule}")

    def to_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Distribution":
        """The paper's distribution with the ranges in `data` replaced (any subset of fields)."""
        allowed = [f.name for f in dataclasses.fields(cls)]
        for key in data:
            if key not in allowed:
                near = difflib.get_close_matches(str(key)[:100], allowed, n=1)
                hint = f"; did you mean '{near[0]}'?" if near else ""
                raise UserError(f"distribution field {excerpt(str(key))} is not known{hint} (allowed: {', '.join(allowed)})")
        return dataclasses.replace(PAPER_DISTRIBUTION, **data)

    @classmethod
    def from_file(cls, path: str | Path) -> "Distribution":
        from .jsonio import loads_user_json, read_text_file

        path = Path(path)
        data = loads_user_json(read_text_file(path, "distribution file"), str(path))
        if not isinstance(data, dict):
            raise UserError(f"{path}: a distribution is a JSON object of ranges, e.g. {{\"T_max\": [9, 10]}}")
        return cls.from_dict(data)


PAPER_DISTRIBUTION = Distribution()


def check_root_seed(root_seed: Any) -> int:
    """A root seed as an int, refused unless an integer >= 0 (numpy's SeedSequence takes no
    negative entropy: a negative seed used to fail in every worker, each record `crashed`)."""
    if not is_int(root_seed, 0):
        raise UserError(f"seed {excerpt(root_seed)}: a root seed must be an integer >= 0")
    return int(root_seed)


def problem_seed(root_seed: int, index: int) -> np.random.SeedSequence:
    """The seed of problem `index` of `root_seed`: child `index` of SeedSequence(root).spawn(n)."""
    check_root_seed(root_seed)
    if index < 0:
        raise ProblemError("index", index, "must be >= 0")
    return np.random.SeedSequence(int(root_seed), spawn_key=(int(index),))


def sample_problem(root_seed: int, index: int, dist: Distribution = PAPER_DISTRIBUTION) -> Problem:
    """Problem `index` of root seed `root_seed`, reproducible on its own."""
    rng = np.random.default_rng(problem_seed(root_seed, index))
    u = lambda lo_hi, n=None: rng.uniform(lo_hi[0], lo_hi[1], n)  # noqa: E731
    r0 = (u(dist.r_up), *u(dist.r_lateral, 2))
    v0 = (u(dist.v_up), *u(dist.v_lateral, 2))
    theta, phi = np.deg2rad(u(dist.tilt_deg, 2))
    q0 = euler_to_quaternion(0.0, theta, phi)
    omega0 = (0.0, *np.deg2rad(u(dist.omega_lateral_deg, 2)))
    m_wet, m_dry = u(dist.m_wet), u(dist.m_dry)
    delta = u(dist.delta_max_deg)
    T_max, T_min = u(dist.T_max), u(dist.T_min)
    return Problem(r0=r0, v0=v0, q0=q0, omega0=omega0, m_wet=m_wet, m_dry=m_dry,
                   T_min=T_min, T_max=T_max, delta_max_deg=delta)


def euler_to_quaternion(psi: float, theta: float, phi: float) -> Quat:
    """q_{B<-I} for intrinsic rotations psi about e1 (up), theta about e2, phi about e3 [rad]."""
    def axis(i: int, a: float) -> np.ndarray:
        q = np.zeros(4)
        q[0], q[1 + i] = math.cos(a / 2), math.sin(a / 2)
        return q

    from .dynamics import quat_mul

    q = quat_mul(quat_mul(axis(0, psi), axis(1, theta)), axis(2, phi))
    q /= np.linalg.norm(q)
    return tuple(float(c) for c in q)  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------------

def _check_finite(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ProblemError(name, value, "must be a number")
    if not math.isfinite(float(value)):
        raise ProblemError(name, value, "must be finite")


def _vector(name: str, value: Any, n: int) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ProblemError(name, value, f"must be a list of {n} numbers")
    if len(value) != n:
        raise ProblemError(name, _plain(value), f"must have exactly {n} components (got {len(value)})")
    for i, c in enumerate(value):
        _check_finite(f"{name}[{i}]", c)
    return tuple(float(c) for c in value)


def _inertia(value: Any) -> tuple[Vec3, Vec3, Vec3]:
    """J_B as a 3x3 symmetric positive-definite matrix, or 3 numbers for a diagonal one."""
    arr = np.asarray(value, dtype=object)
    if arr.shape == (3,):
        rows = np.diag(_vector("J_B", value, 3))
    elif arr.shape == (3, 3):
        rows = np.array([_vector(f"J_B[{i}]", row, 3) for i, row in enumerate(value)])
    else:
        raise ProblemError("J_B", _plain(value), "must be 3 numbers (diagonal) or a 3x3 matrix")
    if not np.allclose(rows, rows.T) or np.linalg.eigvalsh(rows).min() <= 0:
        raise ProblemError("J_B", rows.tolist(), "must be symmetric positive definite")
    return tuple(tuple(float(c) for c in row) for row in rows)  # type: ignore[return-value]


def _stc_from_dict(value: Any) -> StcAoa:
    if isinstance(value, StcAoa):
        return value
    if not isinstance(value, Mapping):
        raise ProblemError("stc_aoa", value, "must be an object like {\"V_alpha\": 2.0, \"alpha_max_deg\": 10.0} or null")
    allowed = [f.name for f in dataclasses.fields(StcAoa)]
    for key in value:
        if key not in allowed:
            near = difflib.get_close_matches(str(key)[:100], allowed, n=1)
            hint = f"; did you mean '{near[0]}'?" if near else ""
            raise ProblemError(f"stc_aoa.{excerpt(str(key))}", value[key], f"is not a known field{hint} (allowed: {', '.join(allowed)})")
    return StcAoa(**value)


def _plain(value: Any) -> Any:
    """JSON-friendly copy of tuples / numpy values."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
