"""The one-step student of a model's few-step sampler, as inference uses it (`sampler="distilled"`).

The student S is the teacher's backbone read as an image-to-image map (no energy): a draw is
one forward pass without gradients from the (inpainted) start noise to the sample, for the
problem's condition and boundary values. It is trained by distill.py.

MODEL_DIR/distilled/ (DISTILLED_DIR)
    student.json, student.safetensors   EMA weights, network config, the teacher's weights
                                        hash, the teacher map (DDIM steps), training summary

A student is bound to its teacher by the SHA-256 of the teacher's weights file, and to the
scaled space it draws in by the SHA-256 of the teacher's scaler (all a draw reads of the model).
A student that carries that scaler in its weights file ("scaler.*", `own_scaler` in
student.json; every student distill writes) draws in it whatever the model's own scaled space
is, so a model retrained in another one keeps its earlier student until its own is distilled.
load_student takes such a student, the student of the model's own weights, or one made in the
same scaled space (a retrained model that kept the scaler); the sampler says `from_teacher`
False where the teacher it names is another. Any other is refused (it would draw in another
space).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .. import __version__
from ..models import DISTILLED_DIR, MODEL_WEIGHTS, STUDENT_JSON, STUDENT_WEIGHTS, student_fits
from .checkpoint import ModelError, built_to_match, check_weights, file_sha256, read_weights, write_json_atomic
from .networks import BACKBONES, NetConfig, cpu_kernels_for
from .representation import TrajectoryScaler

FORMAT = "trajdiffuser.distilled"
FORMAT_VERSION = 1


class DistilledSampler:
    """The student: one forward pass from start noise to sample (scaled image space)."""

    def __init__(self, net: nn.Module, meta: dict[str, Any], cfg: NetConfig, scaler: TrajectoryScaler,
                 from_teacher: bool = True) -> None:
        self.net = net.eval()
        self.meta = meta
        self.cfg = cfg  # its condition input may differ from a teacher's (cond_state)
        self.scaler = scaler  # the scaled space it draws in (its own, or the model's)
        self.from_teacher = from_teacher  # distilled from the weights it is loaded with

    @property
    def teacher_steps(self) -> int:
        return int(self.meta["teacher"]["steps"])

    def draw(self, x_T: torch.Tensor, cond: torch.Tensor, inpaint, clip_x0) -> torch.Tensor:
        with torch.no_grad(), cpu_kernels_for(x_T):
            x0 = student_forward(self.net, inpaint(x_T), cond)
        return inpaint(clip_x0(x0))


def student_forward(net: nn.Module, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """The backbone at a fixed time input: the student has one step."""
    return net(x, torch.zeros(x.shape[0], dtype=torch.long, device=x.device), cond)


def build_student(cfg: NetConfig) -> nn.Module:
    return BACKBONES[cfg.arch](cfg)


def weights_sha256(model_dir: Path) -> str:
    """The teacher's identity a student is bound to: the SHA-256 of its weights file."""
    return file_sha256(model_dir / MODEL_WEIGHTS)


def save_student(out: Path, net: nn.Module, cfg: NetConfig, meta: dict[str, Any], scaler: TrajectoryScaler) -> None:
    """The student's files; its weights file carries `scaler`, the scaled space it draws in."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (STUDENT_WEIGHTS + ".tmp")
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    tensors.update(scaler.to_tensors())
    save_file(tensors, str(tmp))
    sha = file_sha256(tmp)
    tmp.replace(out / STUDENT_WEIGHTS)
    write_json_atomic(out / STUDENT_JSON, {"format": FORMAT, "format_version": FORMAT_VERSION,
                                           "code_version": __version__, "net": cfg.to_dict(), **meta,
                                           "scaler_sha256": scaler.sha256(), "own_scaler": True,
                                           "weights_sha256": sha})


def read_student_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """A student's network weights and the tensors of the scaler it carries (none: {})."""
    weights = read_weights(path)
    scaler = {k: weights.pop(k) for k in [k for k in weights if k.startswith("scaler.")]}
    return weights, scaler


def load_student(model_dir: Path, scaler=None, weights_sha: str | None = None) -> DistilledSampler | None:
    """The distilled sampler of the model in `model_dir` (whose scaler is `scaler` and weights
    hash `weights_sha`, computed here where not given), or None if it has none; see the module
    docstring for which it takes and which it refuses."""
    out = model_dir / DISTILLED_DIR
    path = out / STUDENT_JSON
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path}: corrupt distilled-sampler description ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: not a trajdiffuser distilled sampler of format version {FORMAT_VERSION}")
    fits, from_teacher = student_fits(doc, weights_sha or weights_sha256(model_dir),
                                      None if scaler is None else scaler.sha256())
    if not fits:
        raise ModelError(f"{out}: was distilled from other teacher weights than {model_dir / MODEL_WEIGHTS}, in "
                         f"another scaled space; run `trajdiffuser distill` again or remove {out}")
    weights, scaler_tensors = read_student_weights(out / STUDENT_WEIGHTS)
    check_weights(out / STUDENT_WEIGHTS, doc)
    own = TrajectoryScaler.from_tensors(scaler_tensors) if doc.get("own_scaler") else None
    if own is not None and own.sha256() != doc.get("scaler_sha256"):
        raise ModelError(f"{out}: its scaler is not the one {STUDENT_JSON} names")
    try:
        cfg = NetConfig.from_dict(doc["net"])
        net = built_to_match(lambda: build_student(cfg), weights)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{out}: the weights do not match the distilled sampler's description ({first})") from None
    return DistilledSampler(net, doc, cfg, own or scaler, from_teacher)
