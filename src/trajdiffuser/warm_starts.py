"""Warm-started generation: TrajDiffuser draws each problem's initial guess for SCvx.

`WarmStarts(model_dir)` is a source of initial guesses for `dataset.generate` (the protocol
dataset.guesses.InitialGuesses): the CLI (`generate --warm-start`) and bench build it and pass
it in, so that the store never imports the model. The model runs in the writing process, one
problem at a time as the executor asks for the next task, and the guess travels in the task,
so workers (local or on a Ray cluster) need neither torch nor the model files. One draw per
problem with the model's `land` sampler (the distilled one where the model has it): its draws
for one problem are nearly alike (docs/journal.md), so ranking several does not pay here. A
worker falls back to the cold start when the warm start does not converge (records.solve_task).

Reproducible like a cold store: the draw for problem i is seeded from (root seed, i) alone and
made with one torch thread, so a resumed run draws the same guesses as an uninterrupted one.
The store's identity names the weights (SHA-256), so a resume with another model is refused.
"""

from __future__ import annotations

import hashlib
import json
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .dataset.guesses import GuessedTasks
from .dataset.records import Task, task_problem
from .errors import UserError
from .models import DISTILLED_DIR, MODEL_JSON, MODEL_WEIGHTS, SHIPPED_MODEL, STUDENT_JSON, STUDENT_WEIGHTS, student_fits
from .sampling_plan import ModelFacts, resolve_plan


class WarmStarts:
    """The model that draws the warm starts of a generation, and how it draws them (a
    dataset.guesses.InitialGuesses).

    What the store's identity needs (the weights' hashes, the sampler, K) is read from the
    model's files at once; the model itself (torch and the weights, ~1 s) loads in a thread,
    while the workers start, and the first draw waits for it."""

    def __init__(self, model_dir: str | Path | None) -> None:
        self.model_dir = Path(model_dir) if model_dir else SHIPPED_MODEL
        weights, doc = self.model_dir / MODEL_WEIGHTS, self.model_dir / MODEL_JSON
        if not (doc.is_file() and weights.is_file()):
            raise UserError(f"--warm-start {self.model_dir}: not a trajdiffuser model directory (no {MODEL_JSON} "
                            f"and {MODEL_WEIGHTS})")
        description = _read_json(doc)
        self.K = int(description.get("net", {}).get("K", 0))
        model_sha = _sha256(weights)
        student = _student_sha256(self.model_dir, model_sha, description.get("scaler_sha256"))
        # the plan `land` uses (the distilled sampler where the model has it), from the model's files
        T = (description.get("schedule") or {}).get("T")
        self.plan = resolve_plan(ModelFacts(None if T is None else int(T), student is not None), for_land=True)
        self.identity: dict[str, Any] = {"model_sha256": model_sha, "student_sha256": student,
                                         "sampler": self.plan.sampler, "steps": self.plan.schedule_steps,
                                         "samples": 1}
        self._model, self._error = None, None
        self._loading = threading.Thread(target=self._load, name="trajdiffuser-warm-start-model", daemon=True)
        self._loading.start()

    def _load(self) -> None:
        try:
            from .diffusion import TrajDiffuser

            self._model = TrajDiffuser.load(self.model_dir)
        except Exception as exc:  # raised again, in the caller's thread, by the first draw
            self._error = exc

    @property
    def model(self):
        self._loading.join()
        if self._error is not None:
            raise self._error
        return self._model

    def check(self, K: int) -> None:
        if K != self.K:
            raise UserError(f"--warm-start: the model draws K = {self.K} nodes, the problems have K = {K}")

    def attach(self, task: Task) -> Task:
        """`task` with the model's warm start for its problem (unchanged if the problem is
        refused as infeasible before any solve: the worker answers that without a guess)."""
        problem = task_problem(task)
        if problem.infeasibility_reason() is not None:
            return task
        model = self.model
        import torch

        from .sampling_plan import resolve_plan

        plan = resolve_plan(model, self.plan.sampler, self.plan.steps, for_land=True)  # with the model's T

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the same bits on every run (and no contention with the workers)
        try:
            draw = model.sample(problem, n=1, steps=plan.steps, sampler=plan.sampler,
                                seed=draw_seed(task.root_seed, task.index), guidance=plan.guidance,
                                spacing=plan.spacing, guidance_below=plan.guidance_below)
        finally:
            torch.set_num_threads(threads)
        return replace(task, warm_start=(draw.z[0], float(draw.t_f[0])))

    def tasks(self, tasks: Sequence[Task]) -> GuessedTasks:
        """`tasks`, each given its warm start only when an executor takes it."""
        return GuessedTasks(tasks, self.attach)


def draw_seed(root_seed: int, index: int) -> int:
    """The noise seed of problem `index`'s draw: from (root seed, index) alone."""
    return int(np.random.SeedSequence([int(root_seed), int(index)]).generate_state(1)[0])


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"--warm-start: {path} is corrupt ({exc})") from None
    return doc if isinstance(doc, dict) else {}


def _student_sha256(model_dir: Path, model_sha: str, scaler_sha: str | None) -> str | None:
    """The distilled sampler's weights hash, or None where the model has none. A student that
    does not fit the model (models.student_fits) is refused here already (the loader refuses it
    too), so that the store is not created for a model that then fails to load."""
    doc_path = model_dir / DISTILLED_DIR / STUDENT_JSON
    if not doc_path.is_file():
        return None
    if not student_fits(_read_json(doc_path), model_sha, scaler_sha)[0]:
        raise UserError(f"--warm-start: {doc_path.parent} was distilled from other teacher weights than "
                        f"{model_dir / MODEL_WEIGHTS}, in another scaled space; run `trajdiffuser distill` again "
                        "or remove it")
    return _sha256(model_dir / DISTILLED_DIR / STUDENT_WEIGHTS)
