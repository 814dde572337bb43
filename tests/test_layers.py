"""Dependencies point one way (docs: DESIGN.md): importing a lower layer loads none of the later
stages nor their heavy libraries. Each import runs in a fresh interpreter."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _loaded_after(code: str, watched: list[str]) -> list[str]:
    code = f"import json, sys\n{code}\nprint(json.dumps([m for m in {watched!r} if m in sys.modules]))\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _loaded_after_import(module: str, watched: list[str]) -> list[str]:
    return _loaded_after(f"import {module}", watched)


@pytest.mark.parametrize("module,forbidden", [
    # the store never imports the model or `land`: a warm-started generation is handed its guesses
    ("trajdiffuser.dataset", ["torch", "trajdiffuser.guidance", "trajdiffuser.diffusion", "trajdiffuser.warm_starts",
                              "trajdiffuser.compose", "cvxpy", "sklearn", "matplotlib"]),
    # the optimizer's default solver needs neither CVXPY (other solvers import it when used) nor plotting
    ("trajdiffuser.optimizer", ["cvxpy", "sklearn", "matplotlib", "torch", "trajdiffuser.guidance"]),
])
def test_importing_a_layer_loads_none_of_the_later_stages(module, forbidden):
    assert _loaded_after_import(module, forbidden) == []


def test_loading_a_model_for_inference_loads_no_training_code():
    """The model and its one-step student (diffusion/student.py) load without the training loop,
    the trainers or the teacher pairs."""
    code = ("from trajdiffuser.diffusion import TrajDiffuser\n"
            "assert TrajDiffuser.load().student is not None  # the shipped model has its student")
    training = ["trajdiffuser.diffusion.train", "trajdiffuser.diffusion.distill", "trajdiffuser.diffusion.loop",
                "trajdiffuser.diffusion.pairs"]
    assert _loaded_after(code, training) == []
