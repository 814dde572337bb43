"""Strict JSON for everything the tool prints or writes: NaN and inf become null, numpy
scalars become Python numbers, one object per document."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UserError, excerpt

MAX_INPUT_BYTES = 1 << 20  # a problem, distribution or composition file is a few kB; 1 MiB is generous


def read_text_file(path: str | Path, what: str, max_bytes: int = MAX_INPUT_BYTES,
                   error: type[UserError] = UserError) -> str:
    """The UTF-8 text of a user's input file, refused with one line (naming the file and `what`
    it should be) when it is missing, not a regular file, larger than `max_bytes` (checked
    while reading, so /dev/zero or a FIFO cannot fill memory) or not text."""
    path = Path(path)
    try:
        if path.is_dir():
            raise error(f"{path}: is a folder, not a {what}")
        if path.exists() and not path.is_file() and str(path) not in ("/dev/zero", "/dev/stdin"):
            raise error(f"{path}: not a regular file (a pipe or device would block); a {what} is a file")
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"cannot read {what} '{path}': {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(f"{path}: larger than {max_bytes // 1024} KiB; a {what} is a small text file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.start}); a {what} is a JSON text file") from None


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def loads_user_json(text: str, where: str, error: type[UserError] = UserError) -> Any:
    """json.loads for a user's document, with its faults as one-line UserErrors."""
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except _DuplicateKey as exc:  # json keeps the last silently: a typo'd edit would go unseen
        raise error(f"{where}: key {excerpt(str(exc))} appears twice in one object") from None
    except json.JSONDecodeError as exc:
        raise error(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise error(f"{where}: JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4,300 digits
        raise error(f"{where}: a value cannot be read ({str(exc)[:60]})") from None


def finite_or_none(x: float | None) -> float | None:
    """A number for a JSON summary: a float, or None where it is missing, NaN or inf."""
    return None if x is None or not math.isfinite(x) else float(x)


def json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps(obj: Any, indent: int | None = None) -> str:
    return json.dumps(json_safe(obj), allow_nan=False, indent=indent)
