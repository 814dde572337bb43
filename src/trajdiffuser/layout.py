"""The one trajectory layout used everywhere: the paper's 17 x K matrix z (Eq. trajectory).

Rows, in order: r (3), v (3), q (4), omega (3), m (1) -- the 14 states x -- then T (3), the
body-frame thrust u. Columns are the K temporal nodes, uniformly spaced in normalized time
tau in [0, 1]; the physical time of node k is k / (K - 1) * t_f.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import GuessError

R, V, Q, OMEGA, M, T = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 14), slice(14, 17)
STATE = slice(0, 14)
CONTROL = slice(14, 17)
N_STATE, N_CONTROL, N_ROWS = 14, 3, 17
M_ROW = 13  # the mass row as an int index

GROUPS: dict[str, slice] = {"r": R, "v": V, "q": Q, "omega": OMEGA, "m": M, "T": T}
ROW_NAMES: tuple[str, ...] = (
    "r_up", "r_2", "r_3", "v_up", "v_2", "v_3", "q0", "q1", "q2", "q3",
    "omega_1", "omega_2", "omega_3", "m", "T_1", "T_2", "T_3",
)


def join(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """States (14 x K) and controls (3 x K) -> z (17 x K)."""
    return np.vstack([x, u])


def times(t_f: float, K: int) -> np.ndarray:
    """Physical node times [-]."""
    return np.linspace(0.0, t_f, K)


@dataclass(frozen=True)
class Trajectory:
    """A trajectory in the paper's layout: z (17 x K, physical units) and the final time t_f."""

    z: np.ndarray
    t_f: float

    def __post_init__(self) -> None:
        z = np.array(self.z, dtype=float)  # own copy: frozen means frozen
        if z.ndim != 2 or z.shape[0] != N_ROWS or z.shape[1] < 3:
            raise GuessError(f"trajectory 'z' must have shape (17, K >= 3), got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise GuessError("trajectory 'z' must be finite")
        if not (np.isfinite(self.t_f) and self.t_f > 0):
            raise GuessError(f"trajectory 't_f' must be a finite number > 0, got {self.t_f!r}")
        z.setflags(write=False)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "t_f", float(self.t_f))

    @property
    def K(self) -> int:
        return self.z.shape[1]

    @property
    def x(self) -> np.ndarray:
        return self.z[STATE]

    @property
    def u(self) -> np.ndarray:
        return self.z[CONTROL]

    def group(self, name: str) -> np.ndarray:
        return self.z[GROUPS[name]]

    @property
    def times(self) -> np.ndarray:
        return times(self.t_f, self.K)

    def save_npz(self, path: str | Path, **extra) -> None:
        np.savez(path, z=self.z, t_f=self.t_f, **extra)

    @classmethod
    def load_npz(cls, path: str | Path) -> "Trajectory":
        try:
            with np.load(path, allow_pickle=False) as data:
                if "z" not in data or "t_f" not in data:
                    raise GuessError(f"{path}: guess file must hold arrays 'z' (17 x K) and 't_f'")
                return cls(z=data["z"], t_f=float(np.asarray(data["t_f"]).reshape(-1)[0]))
        except (OSError, ValueError) as exc:
            if isinstance(exc, GuessError):
                raise
            raise GuessError(f"{path}: not a readable .npz guess file ({exc})") from None
