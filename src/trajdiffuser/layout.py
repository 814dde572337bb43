"""The one trajectory layout used everywhere: the paper's 17 x K matrix z (Eq. trajectory).

Rows, in order: r (3), v (3), q (4), omega (3), m (1) -- the 14 states x -- then T (3), the
body-frame thrust u. Columns are the K temporal nodes, uniformly spaced in normalized time
tau in [0, 1]; the physical time of node k is k / (K - 1) * t_f.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import GuessError, excerpt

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


MAX_GUESS_BYTES = 1 << 22  # 4 MiB: a 17 x K guess is ~3 kB at K = 20
MAX_GUESS_ARRAY_BYTES = 1 << 20  # per array: 17 x 200 float64 is 27 kB
_NPY_MAGIC = b"\x93NUMPY"


def _check_npz_shapes(path: Path) -> None:
    """Refuse a file whose arrays claim more than a guess can hold, from their headers alone
    (a few hundred compressed bytes can declare terabytes): every member of an archive that
    is an array, whatever its name, or the file itself when it is a bare .npy."""
    import zipfile

    def check(stream, name: str) -> None:
        if stream.read(len(_NPY_MAGIC)) != _NPY_MAGIC or not stream.seekable():
            return  # not an array: np.load decides what it is
        stream.seek(0)
        version = np.lib.format.read_magic(stream)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, _, dtype = read_header(stream)
        if float(np.prod(shape, dtype=np.float64)) * dtype.itemsize > MAX_GUESS_ARRAY_BYTES:
            raise GuessError(f"{path}: array '{name[:40]}' of shape {str(shape)[:60]} is far larger "
                             f"than a guess (17 x K <= 200 nodes)")

    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                with archive.open(info) as member:
                    check(member, info.filename.removesuffix(".npy"))
    else:
        with open(path, "rb") as f:
            check(f, path.name)


def save_npz_atomic(path: str | Path, **arrays) -> Path:
    """np.savez to exactly `path`, through a temporary file renamed over it at the end."""
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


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
            raise GuessError(f"trajectory 't_f' must be a finite number > 0, got {excerpt(self.t_f)}")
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

    def save_npz(self, path: str | Path, **extra) -> Path:
        """Write exactly `path` (numpy would append '.npz' to any other name), atomically: a
        file that is there is either the old one or the whole new one."""
        return save_npz_atomic(path, z=self.z, t_f=self.t_f, **extra)

    @classmethod
    def load_npz(cls, path: str | Path) -> "Trajectory":
        """A guess or solution .npz (arrays z: 17 x K, t_f), refused with one line if it is
        anything else: missing, empty, truncated, an .npy, too large, of the wrong shape."""
        import zipfile

        path = Path(path)
        try:
            if path.is_dir():
                raise GuessError(f"{path}: is a folder, not a guess file")
            if not path.is_file():
                raise GuessError(f"{path}: not a regular file; a guess is an .npz file")
            if path.stat().st_size > MAX_GUESS_BYTES:
                raise GuessError(f"{path}: larger than {MAX_GUESS_BYTES // 1024} KiB; a guess (17 x K, t_f) is small")
            _check_npz_shapes(path)
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise GuessError(f"{path}: an .npy array, not an .npz archive with 'z' and 't_f' (np.savez)")
            with data:
                if "z" not in data or "t_f" not in data:
                    raise GuessError(f"{path}: guess file must hold arrays 'z' (17 x K) and 't_f'")
                t_f = np.asarray(data["t_f"])
                if t_f.size != 1 or t_f.dtype.kind not in "fiu":
                    raise GuessError(f"{path}: 't_f' must be one number, got {t_f.dtype} of shape {t_f.shape}")
                z = data["z"]
                if z.dtype.kind not in "fiu":
                    raise GuessError(f"{path}: 'z' must be numbers, got {z.dtype}")
                return cls(z=z, t_f=float(t_f.reshape(-1)[0]))
        except GuessError:
            raise
        except MemoryError:
            raise GuessError(f"{path}: its arrays do not fit in memory; a guess (17 x K, t_f) is small") from None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            why = getattr(exc, "strerror", None) or str(exc)[:80] or type(exc).__name__
            raise GuessError(f"{path}: not a readable .npz guess file ({why})") from None
