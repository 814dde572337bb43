"""Model checkpoints: safetensors weights plus a JSON document, no pickles.

MODEL_DIR/
    model.json          format, network config, schedule, dataset fingerprint, code version,
                        training summary, the SHA-256 of model.safetensors (checked on load:
                        a damaged weight still parses, and would sample silently) and of the
                        scaler (the scaled space a student is bound to, student.py)
    model.safetensors   EMA network weights ("net.*") and the scaler's arrays ("scaler.*";
                        "scaler.rate_map" where omega is the torque's integral, representation.py)
    train_state.*       (training only) raw weights, EMA, Adam moments and the step, for resume
    distilled/          (optional) the one-step student of the few-step sampler (student.py)

The shipped model lives in the package (trajdiffuser/models/default) and is what
`load_model(None)` returns.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from .. import __version__
from ..errors import UserError
from ..models import MODEL_JSON, MODEL_WEIGHTS, SHIPPED_MODEL
from .model import TrajDiffuser
from .networks import EnergyModel, NetConfig
from .representation import TrajectoryScaler
from .schedule import cosine_schedule

FORMAT = "trajdiffuser.model"
FORMAT_VERSION = 1


class ModelError(UserError):
    """A model directory that is missing, foreign or corrupt."""


def save_model(model_dir: str | Path, net: EnergyModel, scaler: TrajectoryScaler, meta: dict[str, Any]) -> Path:
    """Write model.json and model.safetensors (each atomically: temp file, then rename)."""
    from safetensors.torch import save_file

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    tensors.update(scaler.to_tensors())
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "code_version": __version__,
           "net": net.cfg.to_dict(), "schedule": {"kind": "cosine", "T": 1000, "s": 0.008}, **meta,
           "scaler_sha256": scaler.sha256()}
    tmp = model_dir / (MODEL_WEIGHTS + ".tmp")
    save_file(tensors, str(tmp))
    doc["weights_sha256"] = file_sha256(tmp)
    tmp.replace(model_dir / MODEL_WEIGHTS)
    write_json_atomic(model_dir / MODEL_JSON, doc)
    return model_dir


def file_sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def check_weights(path: Path, doc: dict[str, Any]) -> str:
    """The weights file's SHA-256; a file whose hash differs from the one its description
    records is refused (descriptions written before the hash was recorded have none, and are
    read as they are)."""
    sha = file_sha256(path)
    expected = doc.get("weights_sha256")
    if expected is not None and sha != expected:
        raise ModelError(f"{path}: damaged weights file (its SHA-256 is not the one {path.parent.name}'s "
                         "description records)")
    return sha


def load_model(model_dir: str | Path | None = None) -> TrajDiffuser:
    model_dir = Path(model_dir) if model_dir is not None else SHIPPED_MODEL
    doc = read_model_json(model_dir)
    tensors = read_weights(model_dir / MODEL_WEIGHTS)
    weights_sha = check_weights(model_dir / MODEL_WEIGHTS, doc)
    try:
        cfg = NetConfig.from_dict(doc["net"])
        scaler = TrajectoryScaler.from_tensors(tensors)
        state = {k[4:]: v for k, v in tensors.items() if k.startswith("net.")}
        net = built_to_match(lambda: EnergyModel(cfg), state)
        T = int(doc["schedule"]["T"])
        if not 1 <= T <= MAX_SCHEDULE_T:  # a damaged or hostile file must not allocate T-sized tables
            raise ValueError(f"schedule T = {str(T)[:20]} is outside [1, {MAX_SCHEDULE_T}]")
        schedule = cosine_schedule(T, float(doc["schedule"]["s"]))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{model_dir}: the weights do not match the model description ({first})") from None
    if scaler.K != cfg.K:
        raise ModelError(f"{model_dir}: scaler is for K = {scaler.K} nodes but the network for K = {cfg.K}")
    from .student import load_student

    return TrajDiffuser(net, scaler, schedule, doc, student=load_student(model_dir, scaler, weights_sha))


def built_to_match(build: Callable[[], torch.nn.Module], state: dict[str, torch.Tensor]) -> torch.nn.Module:
    """build(), its weights `state`, once the network it describes is known to have exactly
    the tensors of `state`: compared first on the meta device (no memory), so a description
    that asks for more than its weights file holds is refused before anything is allocated."""
    with torch.device("meta"):
        _check_keys(build(), state)
    net = build()
    net.load_state_dict(state, strict=True)
    return net


def _check_keys(net: torch.nn.Module, state: dict[str, torch.Tensor]) -> None:
    expected = net.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [k for k in expected if k in state and state[k].shape != expected[k].shape]
    problems = [f"{len(v)} {what} (e.g. {v[0]})" for what, v in
                (("missing", missing), ("unexpected", unexpected), ("of the wrong shape", wrong)) if v]
    if problems:
        raise ValueError("tensors " + "; ".join(problems))


MAX_SCHEDULE_T = 100_000  # diffusion steps a checkpoint may declare (the models here use 1,000)


def read_model_json(model_dir: Path) -> dict[str, Any]:
    path = model_dir / MODEL_JSON
    if not model_dir.is_dir():
        raise ModelError(f"{model_dir}: no such model directory")
    if not path.is_file():
        raise ModelError(f"{model_dir}: not a trajdiffuser model (no {MODEL_JSON})")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ModelError(f"{path}: corrupt model description ({str(exc)[:80]})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ModelError(f"{path}: not a trajdiffuser model (format is {doc.get('format')!r}"
                         if isinstance(doc, dict) else f"{path}: not a trajdiffuser model")
    if doc.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: model format version {doc.get('format_version')} is not supported "
                         f"(this trajdiffuser reads version {FORMAT_VERSION})")
    return doc


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise ModelError(f"{path}: weights file is missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ModelError(f"{path}: corrupt weights file ({exc})") from None


def write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
