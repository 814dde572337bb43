"""Shipped model checkpoints (package data), and the file layout of every model directory.

default/ is what `TrajDiffuser.load()` returns, drag/ the 3-DoF drag model of composition.
The names live here, free of torch, so that code which only reads a model's files (hashing
them for a dataset's identity, warm_starts.py) need not import it.
"""

from pathlib import Path

SHIPPED_MODEL = Path(__file__).resolve().parent / "default"
SHIPPED_DRAG_MODEL = Path(__file__).resolve().parent / "drag"
MODEL_JSON, MODEL_WEIGHTS = "model.json", "model.safetensors"  # MODEL_DIR/
DISTILLED_DIR = "distilled"  # MODEL_DIR/distilled/: the one-step student (diffusion/student.py)
STUDENT_JSON, STUDENT_WEIGHTS = "student.json", "student.safetensors"
