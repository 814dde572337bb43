"""The dataset store: a Zarr v3 group of record arrays, appended in batches, crash-safe.

Layout (leading axis = record, in the order records were committed, not index order):

    index       (n,)          int64    problem index within the root seed
    problem     (n, 22)       float64  sampled problem fields (records.PROBLEM_COLUMNS)
    status      (n,)          int8     records.STATUS_CODES
    iterations  (n,)          int16    SCvx iterations
    t_f         (n,)          float64  final time (NaN unless converged)
    wall_s      (n,)          float64  solve wall time in its worker [s]
    z           (n, 17, K)    float64  trajectory (layout.py rows; NaN unless converged)
    start       (n,)          int8     records.START_CODES: cold, warm, cold after a failed warm start
                                       (stores made before it had this array read as all cold)

Group attributes under "trajdiffuser": format and version, root seed, the distribution, the
problem template, solver settings, code version, creation time, and `n_committed`.

Every chunk is compressed (zstd) and then carries a CRC32C checksum (Zarr v3's `crc32c`
codec), and every chunk is written even when it holds only fill values, so a store is
damaged exactly when a chunk of its committed records is missing or fails its checksum.
Opening a store checks that (every expected chunk file present; `index` and `status` decoded
and consistent: unique indices in [0, n_requested), known status codes); the big arrays are
decoded, and their checksums checked, when they are read (`read`, so `data info`, which
fingerprints every record, and training check them all). A damaged store is refused with a
StoreError naming the array and chunk. Stores written before checksums (zstd only, and chunks
of fill values left unwritten) still open and read; for them a chunk may be missing only
where its records can hold nothing but fill values (see `_required_chunks`).

A `crashed` record (its worker died) is not final: a resumed run solves its index again and
overwrites that row in place (`append`), so a rerun ends with the store of an uninterrupted
run.

Why it survives SIGKILL: Zarr's local store writes every chunk and metadata document to a
temporary file and renames it into place, so each file is always either the old or the new
version. A batch is written to the arrays first; only then is `n_committed` raised. Rows past
`n_committed` (a batch cut off by a kill) are ignored by readers and overwritten by the next
batch, so a resumed run neither duplicates nor loses an index. A retried `crashed` row is
overwritten field by field with its `status` last: a kill before that leaves the row
`crashed` (so retried again), never a final status beside the fields of the crashed record.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..errors import UserError
from ..layout import N_ROWS
from .records import N_PROBLEM, PROBLEM_COLUMNS, START_CODES, STATUS_CODES, problem_from_vector

FORMAT = "trajdiffuser.dataset"
FORMAT_VERSION = 1
ATTR_KEY = "trajdiffuser"
RECORDS_PER_CHUNK = 1024

# name -> (dtype, per-record shape given K, fill value)
_ARRAYS: dict[str, tuple[str, Any, Any]] = {
    "index": ("int64", lambda K: (), -1),
    "problem": ("float64", lambda K: (N_PROBLEM,), np.nan),
    "status": ("int8", lambda K: (), -1),
    "iterations": ("int16", lambda K: (), 0),
    "t_f": ("float64", lambda K: (), np.nan),
    "wall_s": ("float64", lambda K: (), np.nan),
    "z": ("float64", lambda K: (N_ROWS, K), np.nan),
    "start": ("int8", lambda K: (), 0),
}
# arrays added after format version 1 was published: a store without one reads its fill value
_OPTIONAL = ("start",)
# a legacy store (no checksums, fill-value chunks not written) must hold these arrays' chunks
# for every committed record (their values are never the fill value); `z`, `t_f`,
# `iterations` (and `start` in a warm-started store) only for chunks with a converged record
_LEGACY_ALWAYS_WRITTEN = ("index", "status", "problem", "wall_s")
_LEGACY_WRITTEN_IF_CONVERGED = ("z", "t_f", "iterations")
# the parameters a resumed run must share with the store (n may grow, workers may change)
IDENTITY_KEYS = ("root_seed", "distribution", "problem_template", "settings", "K", "dynamics", "warm_start")


class StoreError(UserError):
    """A path that is not a usable store of this tool (foreign, corrupt or mismatched)."""


def _zarr():
    import zarr  # imported lazily: the optimizer alone does not need it

    return zarr


class TrajectoryStore:
    """Open with `TrajectoryStore.open(path)` (read) or `TrajectoryStore.create(path, meta)`."""

    def __init__(self, path: Path, group, meta: dict[str, Any]) -> None:
        self.path = path
        self._group = group
        self.meta = meta
        self._retry: dict[int, int] | None = None  # index -> row of the committed crashed records

    # --- opening ------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, meta: dict[str, Any]) -> "TrajectoryStore":
        """A new, empty store at `path` (which must not exist, or be an empty directory)."""
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise StoreError(f"{path}: exists and is not an empty directory; refusing to write into it")
        zarr = _zarr()
        group = zarr.open_group(str(path), mode="w-", zarr_format=3)
        K = int(meta["K"])
        for name, (dtype, shape, fill) in _ARRAYS.items():
            rec_shape = shape(K)
            group.create_array(name, shape=(0, *rec_shape), chunks=(RECORDS_PER_CHUNK, *rec_shape),
                               dtype=dtype, fill_value=fill, compressors=_compressors())
        full = {"format": FORMAT, "format_version": FORMAT_VERSION,
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "problem_columns": list(PROBLEM_COLUMNS), "status_codes": STATUS_CODES,
                **meta, "n_committed": 0}
        group.attrs[ATTR_KEY] = full
        return cls(path, group, full)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> "TrajectoryStore":
        """Open an existing store, checking that it is one of ours and intact."""
        path = Path(path)
        if not path.exists():
            raise StoreError(f"{path}: no such dataset store")
        if not (path / "zarr.json").is_file():
            raise StoreError(f"{path}: not a trajdiffuser dataset store (no zarr.json)")
        zarr = _zarr()
        try:
            group = zarr.open_group(str(path), mode=mode)
            meta = dict(group.attrs.get(ATTR_KEY) or {})
        except Exception as exc:  # zarr raises several types for unreadable metadata
            raise StoreError(f"{path}: corrupt store metadata ({type(exc).__name__}: {exc})") from None
        if meta.get("format") != FORMAT:
            raise StoreError(f"{path}: not a trajdiffuser dataset store (it is a Zarr group without our metadata)")
        if meta.get("format_version") != FORMAT_VERSION:
            raise StoreError(f"{path}: store format version {meta.get('format_version')} is not supported "
                             f"(this trajdiffuser reads version {FORMAT_VERSION})")
        store = cls(path, group, meta)
        store._validate()
        return store

    def _validate(self) -> None:
        """Refuse a damaged store: arrays of the wrong shape, a missing chunk among the committed
        records, an `index` or `status` that is unreadable or inconsistent. Decodes only `index`
        and `status` (1 and 8 bytes a record); the other arrays are checked when read."""
        n = self.n_committed
        K = int(self.meta.get("K", 0))
        for name, (dtype, shape, _) in _ARRAYS.items():
            try:
                arr = self._group[name]
            except KeyError:
                if name in _OPTIONAL:
                    continue
                raise StoreError(f"{self.path}: corrupt store: array '{name}' is missing") from None
            expected = shape(K)
            if arr.shape[1:] != expected or str(arr.dtype) != dtype:
                raise StoreError(f"{self.path}: corrupt store: array '{name}' has shape {arr.shape} and dtype "
                                 f"{arr.dtype}, expected (n, {', '.join(map(str, expected))}) {dtype}")
            if arr.shape[0] < n:
                raise StoreError(f"{self.path}: corrupt store: array '{name}' holds {arr.shape[0]} records "
                                 f"but {n} are committed")
        if n == 0:
            return
        for name in ("index", "status"):  # every legacy store holds these chunks too
            self._check_chunks(name, range(_n_chunks(n)))
        index, status = self._read_block("index", n), self._read_block("status", n)
        bad = ~np.isin(status, list(STATUS_CODES.values()))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise StoreError(f"{self.path}: corrupt store: array 'status' holds unknown code {int(status[row])} "
                             f"at record {row} ({int(bad.sum())} such records)")
        n_requested = self.meta.get("n_requested")
        high = int(n_requested) if isinstance(n_requested, int) else None
        outside = (index < 0) | (index >= high) if high is not None else index < 0
        if outside.any():
            row = int(np.flatnonzero(outside)[0])
            raise StoreError(f"{self.path}: corrupt store: array 'index' holds {int(index[row])} at record {row}, "
                             f"outside [0, {high if high is not None else 'inf'}) ({int(outside.sum())} such records)")
        unique, counts = np.unique(index, return_counts=True)
        if len(unique) < n:
            dup = int(unique[np.argmax(counts > 1)])
            rows = np.flatnonzero(index == dup)[:2].tolist()
            raise StoreError(f"{self.path}: corrupt store: array 'index' holds index {dup} twice "
                             f"(records {rows[0]} and {rows[1]}; {n - len(unique)} duplicates)")
        self._retry = {int(index[r]): int(r) for r in np.flatnonzero(status == STATUS_CODES["crashed"])}
        converged = status == STATUS_CODES["converged"]
        for name in self._arrays():
            if name not in ("index", "status"):
                self._check_chunks(name, self._required_chunks(name, converged))

    def _required_chunks(self, name: str, converged: np.ndarray) -> Iterable[int]:
        """The chunk numbers of array `name` that must exist for the committed records: all of
        them in a store with checksums (written with every chunk); in a legacy one, those that
        can hold a value other than the fill value (zarr then skipped all-fill chunks)."""
        n = len(converged)
        if _has_checksums(self._group[name]) or name in _LEGACY_ALWAYS_WRITTEN:
            return range(_n_chunks(n))
        if name in _LEGACY_WRITTEN_IF_CONVERGED or (name == "start" and self.meta.get("warm_start")):
            return [c for c in range(_n_chunks(n))
                    if converged[c * RECORDS_PER_CHUNK:(c + 1) * RECORDS_PER_CHUNK].any()]
        return ()

    def _check_chunks(self, name: str, chunks: Iterable[int]) -> None:
        """Every chunk file `chunks` of array `name` is present (a listing; nothing decoded)."""
        arr = self._group[name]
        n = self.n_committed
        for c in chunks:
            key = _chunk_key(arr, c)
            if not (self.path / name / key).is_file():
                raise StoreError(f"{self.path}: corrupt store: array '{name}' lacks chunk {key} "
                                 f"({_records(c, n)})")

    def _read_block(self, name: str, n: int) -> np.ndarray:
        """Rows [0, n) of array `name`; a chunk that fails its checksum or cannot be decoded is
        a StoreError naming the array and chunk, not a codec's traceback."""
        arr = self._group[name]
        if n == 0:
            return np.empty((0, *arr.shape[1:]), dtype=arr.dtype)
        try:
            return arr[:n]
        except Exception as exc:  # codecs raise ValueError, RuntimeError, ...; find the chunk
            failure = exc
        for c in range(_n_chunks(n)):  # the slow path, only after a failure: chunk by chunk
            try:
                arr[c * RECORDS_PER_CHUNK:min((c + 1) * RECORDS_PER_CHUNK, n)]
            except Exception as exc:
                raise StoreError(f"{self.path}: corrupt store: array '{name}' chunk {_chunk_key(arr, c)} "
                                 f"({_records(c, n)}) {_why(exc)}") from None
        raise failure  # every chunk decodes on its own: not damage but a bug, with its traceback

    # --- metadata -----------------------------------------------------------------------
    @property
    def n_committed(self) -> int:
        return int(self.meta.get("n_committed", 0))

    def check_identity(self, meta: dict[str, Any]) -> None:
        """Refuse to resume with other arguments than the store was made with."""
        for key in IDENTITY_KEYS:
            if _canonical(self.meta.get(key)) != _canonical(meta.get(key)):
                raise StoreError(
                    f"{self.path}: was generated with a different {key} ({_difference(self.meta.get(key), meta.get(key))}). "
                    f"Resume with the original arguments or choose another --out")

    # --- writing ------------------------------------------------------------------------
    def append(self, records: list[dict[str, Any]], extra_meta: dict[str, Any] | None = None) -> None:
        """Commit a batch: arrays first, then n_committed (see the module docstring). A record
        whose index the store holds as `crashed` (a retry) overwrites that row instead, its
        status written last."""
        if not records:
            return
        retry = self._retry_rows()
        replaced = [(retry[int(r["index"])], r) for r in records if int(r["index"]) in retry]
        new = [r for r in records if int(r["index"]) not in retry]
        names = self._arrays()
        if replaced:
            replaced.sort(key=lambda pair: pair[0])
            rows = np.array([row for row, _ in replaced], dtype=np.int64)
            for name in [k for k in names if k != "status"] + ["status"]:  # status last
                arr = self._writable(name)
                with self._writing(name):
                    arr.oindex[rows] = np.stack([np.asarray(r[name], dtype=arr.dtype) for _, r in replaced])
            for _, r in replaced:
                del retry[int(r["index"])]
        start = self.n_committed
        stop = start + len(new)
        if new:
            for name in names:
                arr = self._writable(name)
                batch = np.stack([np.asarray(r[name], dtype=arr.dtype) for r in new])
                with self._writing(name):
                    arr.resize((stop, *arr.shape[1:]))
                    arr[start:stop] = batch
        self.meta = {**self.meta, **(extra_meta or {}), "n_committed": stop}
        self._group.attrs[ATTR_KEY] = self.meta

    def _writable(self, name: str):
        # every chunk written, fill values or not: a missing chunk then always means damage
        return self._group[name].with_config({"write_empty_chunks": True})

    @contextlib.contextmanager
    def _writing(self, name: str):
        """A chunk that a write must update (a partly filled one) but cannot decode is a
        StoreError naming the array and chunk; other errors (disk full, ...) stay what they are."""
        try:
            yield
        except (OSError, StoreError):
            raise
        except Exception:
            self._read_block(name, self.n_committed)  # a StoreError naming the chunk, if one is damaged
            raise

    def _retry_rows(self) -> dict[int, int]:
        """index -> row of the committed records a resumed run solves again (`crashed`)."""
        if self._retry is None:
            n = self.n_committed
            status = self._read_block("status", n)
            rows = np.flatnonzero(status == STATUS_CODES["crashed"])
            index = self._read_block("index", n)
            self._retry = {int(index[r]): int(r) for r in rows}
        return self._retry

    def update_meta(self, **changes: Any) -> None:
        self.meta = {**self.meta, **changes}
        self._group.attrs[ATTR_KEY] = self.meta

    # --- reading ------------------------------------------------------------------------
    def read(self, status: str | Iterable[str] | None = "converged", fields: Iterable[str] | None = None
             ) -> dict[str, np.ndarray]:
        """Committed records sorted by index, filtered by status ("converged" by default; None =
        all records). Returns numpy arrays keyed by field name."""
        n = self.n_committed
        names = list(fields) if fields is not None else list(_ARRAYS)
        for name in names:
            if name not in _ARRAYS:
                raise UserError(f"unknown dataset field '{name}' (allowed: {', '.join(_ARRAYS)})")
        index = self._read_block("index", n)
        order = np.argsort(index, kind="stable")
        keep = order
        if status is not None:
            codes = self._status_codes(status)
            status_arr = self._read_block("status", n)
            keep = order[np.isin(status_arr[order], codes)]
        out = {}
        present = self._arrays()
        for name in names:
            if name not in present:  # an optional array this older store lacks
                dtype, shape, fill = _ARRAYS[name]
                out[name] = np.full((len(keep), *shape(int(self.meta["K"]))), fill, dtype=dtype)
                continue
            # read the committed block once, then select (Zarr fancy indexing is slower)
            out[name] = self._read_block(name, n)[keep]
        return out

    def _arrays(self) -> list[str]:
        """The record arrays this store has (every one of _ARRAYS but optional ones it predates)."""
        return [name for name in _ARRAYS if name not in _OPTIONAL or name in self._group]

    def problems(self, status: str | Iterable[str] | None = "converged"):
        """The stored problems (as Problem objects), sorted by index."""
        rows = self.read(status, fields=["problem"])["problem"]
        return [problem_from_vector(row, self.meta["problem_template"]) for row in rows]

    def done_indices(self) -> np.ndarray:
        """The indices a resumed run skips: every committed record but the `crashed` ones (a
        worker killed by a signal or by the OOM killer says nothing about the problem, so it
        is solved again; one that crashes its worker every time is retried on every resume,
        which costs a worker restart per run)."""
        n = self.n_committed
        index = self._read_block("index", n)
        return index[self._read_block("status", n) != STATUS_CODES["crashed"]]

    @staticmethod
    def _status_codes(status: str | Iterable[str]) -> list[int]:
        names = [status] if isinstance(status, str) else list(status)
        for s in names:
            if s not in STATUS_CODES:
                raise UserError(f"unknown status '{s}' (allowed: {', '.join(STATUS_CODES)})")
        return [STATUS_CODES[s] for s in names]

    # --- summaries ----------------------------------------------------------------------
    def fingerprint(self) -> str:
        """SHA-256 over the committed records in index order: index, problem, status, t_f and z
        bytes of each (not wall time, which differs between runs)."""
        rec = self.read(status=None, fields=["index", "problem", "status", "t_f", "z"])
        n = len(rec["index"])
        h = hashlib.sha256()
        h.update(f"{FORMAT}/{FORMAT_VERSION}/K={self.meta.get('K')}".encode())
        if n:  # one row of bytes per record: index | problem | status | t_f | z
            rows = np.hstack([np.ascontiguousarray(rec[k]).view(np.uint8).reshape(n, -1)
                              for k in ("index", "problem", "status", "t_f", "z")])
            h.update(rows.tobytes())
        return h.hexdigest()

    def _converged_by_thrust_to_weight(self, problems: np.ndarray, status: np.ndarray) -> dict[str, dict]:
        """Convergence rate among problems with T/W at least 1 and at least 1.05 (the optimizer
        issue's target is stated for T/W >= 1.05): the large-sample check of `bench solve`;
        also without the problems proven infeasible before the solve (feasibility.py)."""
        g = (self.meta.get("problem_template") or {}).get("g", [-1.0, 0.0, 0.0])
        tw = _thrust_to_weight(problems, float(np.linalg.norm(g)))
        converged, infeasible = status == STATUS_CODES["converged"], status == STATUS_CODES["infeasible"]
        out = {}
        for bound in (1.0, 1.05):
            sel = tw >= bound
            n, n_conv, n_inf = int(sel.sum()), int(converged[sel].sum()), int(infeasible[sel].sum())
            out[f">={bound:g}"] = {"n": n, "n_converged": n_conv, "rate": n_conv / n if n else None,
                                   "n_proven_infeasible": n_inf,
                                   "rate_excluding_proven_infeasible": n_conv / (n - n_inf) if n > n_inf else None}
        return out

    def _distribution_changes(self) -> dict[str, list[float]]:
        """The ranges this store was drawn from that are not the paper's ({}: the paper's)."""
        from ..problem import PAPER_DISTRIBUTION

        paper = PAPER_DISTRIBUTION.to_dict()
        return {k: v for k, v in (self.meta.get("distribution") or {}).items() if paper.get(k) != v}

    def info(self) -> dict[str, Any]:
        rec = self.read(status=None, fields=["index", "problem", "status", "iterations", "t_f", "wall_s", "start"])
        status = rec["status"]
        counts = {name: int(np.sum(status == code)) for name, code in STATUS_CODES.items()}
        conv = status == STATUS_CODES["converged"]
        index = rec["index"]
        duplicates = int(len(index) - len(np.unique(index)))
        return {
            "path": str(self.path),
            "n_total": int(len(status)),
            "n_converged": counts["converged"],
            "status_counts": counts,
            "n_requested": self.meta.get("n_requested"),
            # complete: nothing left for a resumed run (no index missing, none crashed)
            "complete": bool(len(index) == self.meta.get("n_requested") and duplicates == 0
                             and counts["crashed"] == 0),
            "duplicate_indices": duplicates,
            "t_f": _stats(rec["t_f"][conv]),
            "iterations": _stats(rec["iterations"][conv].astype(float)),
            "solve_wall_s": _stats(rec["wall_s"][conv]),
            "converged_by_thrust_to_weight": self._converged_by_thrust_to_weight(rec["problem"], status),
            "converged_by_start": {name: int(np.sum(conv & (rec["start"] == code))) for name, code in START_CODES.items()},
            "warm_start": self.meta.get("warm_start"),
            "fingerprint": self.fingerprint(),
            "root_seed": self.meta.get("root_seed"),
            "distribution_changes": self._distribution_changes(),
            "K": self.meta.get("K"),
            "solver": (self.meta.get("settings") or {}).get("solver"),
            "stc_aoa": (self.meta.get("problem_template") or {}).get("stc_aoa"),
            "code_version": self.meta.get("code_version"),
            "created": self.meta.get("created"),
            "generation": self.meta.get("generation"),
        }


def _compressors():
    """zstd, then a CRC32C checksum of the compressed bytes (checked before decompressing)."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return (ZstdCodec(level=0), Crc32cCodec())


def _has_checksums(arr) -> bool:
    return any(type(c).__name__ == "Crc32cCodec" for c in arr.metadata.codecs)


def _n_chunks(n: int) -> int:
    return -(-n // RECORDS_PER_CHUNK)


def _chunk_key(arr, c: int) -> str:
    """The key of chunk `c` along the record axis (the other axes are one chunk), e.g. c/0/0/0."""
    return arr.metadata.encode_chunk_key((c,) + (0,) * (arr.ndim - 1))


def _records(c: int, n: int) -> str:
    return f"records {c * RECORDS_PER_CHUNK}-{min((c + 1) * RECORDS_PER_CHUNK, n) - 1} of {n} committed"


def _why(exc: Exception) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    if "checksum" in text.lower():
        return "fails its checksum"
    return f"cannot be decoded ({type(exc).__name__}: {text[:100]})"


def _thrust_to_weight(problems: np.ndarray, g_norm: float) -> np.ndarray:
    """Maximum thrust-to-weight T_max / (m_wet |g|) of each problem row."""
    col = {name: i for i, name in enumerate(PROBLEM_COLUMNS)}
    return problems[:, col["T_max"]] / (problems[:, col["m_wet"]] * g_norm)


def _stats(values: np.ndarray) -> dict[str, float | None]:
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {"mean": None, "std": None, "min": None, "median": None, "p90": None, "max": None}
    return {"mean": float(values.mean()), "std": float(values.std()), "min": float(values.min()),
            "median": float(np.median(values)), "p90": float(np.percentile(values, 90)),
            "max": float(values.max())}


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _difference(stored: Any, requested: Any) -> str:
    """The differing entries of two metadata values, named (dicts such as the solver settings
    differ in a field or two, which a truncated dump would hide)."""
    if isinstance(stored, dict) and isinstance(requested, dict):
        keys = sorted(k for k in set(stored) | set(requested)
                      if _canonical(stored.get(k)) != _canonical(requested.get(k)))
        return "; ".join(f"{k}: store {_short(stored.get(k))}, this run {_short(requested.get(k))}" for k in keys)
    return f"store {_short(stored)}; this run {_short(requested)}"


def _short(value: Any, limit: int = 80) -> str:
    text = _canonical(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."

