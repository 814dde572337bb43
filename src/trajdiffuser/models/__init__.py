"""Shipped model checkpoints (package data), and the file layout of every model directory.

default/ is what `TrajDiffuser.load()` returns (its states the simulation of its thrust, t_f
from a regression head; README "Representation"), with the one-pass student `land` draws with;
drawn/ the model it was fine-tuned from, whose image holds the states themselves (the student's
teacher, and the partner whose scaled space the drag model shares); drag/ the 3-DoF drag
model of composition.
The names live here, free of torch, so that code which only reads a model's files (hashing
them for a dataset's identity, warm_starts.py) need not import it.
"""

from pathlib import Path

SHIPPED_MODEL = Path(__file__).resolve().parent / "default"
SHIPPED_DRAG_MODEL = Path(__file__).resolve().parent / "drag"
SHIPPED_DRAWN_MODEL = Path(__file__).resolve().parent / "drawn"
MODEL_JSON, MODEL_WEIGHTS = "model.json", "model.safetensors"  # MODEL_DIR/
DISTILLED_DIR = "distilled"  # MODEL_DIR/distilled/: the one-step student (diffusion/student.py)
STUDENT_JSON, STUDENT_WEIGHTS = "student.json", "student.safetensors"


def student_fits(student_doc: dict, model_weights_sha256: str, model_scaler_sha256: str | None) -> tuple[bool, bool]:
    """(fits, from_teacher) of a student description for a model: it fits when it was distilled
    from these weights (from_teacher), or else made in the same scaled space (the SHA-256 of
    the scaler, all a draw reads of the model: a retrained model that kept the scaler, before
    its own student is distilled), or it carries its own scaler. diffusion/student.py and
    warm_starts.py both ask here."""
    teacher = (student_doc.get("teacher") or {}).get("sha256")
    from_teacher = teacher is not None and teacher == model_weights_sha256
    same_space = model_scaler_sha256 is not None and student_doc.get("scaler_sha256") == model_scaler_sha256
    # a student that carries its scaler draws in its own space (diffusion/student.py)
    return from_teacher or same_space or student_doc.get("own_scaler") is True, from_teacher
