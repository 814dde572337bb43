"""One-step distillation of TrajDiffuser's few-step sampler, for the warm starts of `land`.

Why: the energy parameterization makes every network evaluation a forward and a backward
pass, and DDIM needs several: 8 warm starts x 5 steps cost ~0.045 s on the 2-core CPU, as much
as a warm-started solve saves over a cold one (docs/journal.md, "Does the warm start pay?").

What: a student network S (the teacher's backbone, read as an image-to-image map, no energy;
student.py) learns the teacher's deterministic DDIM map from the start noise to the sample,
for the problem's condition and boundary values (knowledge distillation, Luhman & Luhman 2021):

    S(inpaint(x_T), c)  ~  DDIM_teacher(x_T; c, boundary values)     (scaled image space)

so a draw is one forward pass without gradients. The pairs (pairs.py) come from the problems
of the teacher's training store (problems whose index is a multiple of `val_every_index` are
the validation set, as in training), `noises` start noises each. Training is the loop of
loop.py (AdamW, cosine learning rate, EMA, validation, checkpoints, exact resume).

The student is not an energy: composition (compose/) still samples the teacher. Its samples
are judged like the teacher's, by the warm starts they give (`bench warmstart`).

Physics (`physics` > 0, beyond plain distillation): the student's own samples also pay for
their dynamics defects, d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f) through the 6-DoF equations
of motion in torch (torch_dynamics.py), each state group measured in units of the mean
defect of the straight-line guess on the training problems (the yardstick of the sample
metrics). The teacher samples from noised data and leaves defects as large as a straight
line's (docs/journal.md); the student is trained on its samples, so it can be taught to
close them. `optimum_weight` > 0 adds the MSE to the optimizer's solution of the pair's
problem, where the training store has one: the teacher's samples are not on the dynamics, so
the defect alone pulls the student away from them to the nearest trajectory that is, not to
the optimum; the optimum is on the dynamics, so the two terms agree. `init_from` starts the
student from an earlier run's (a fine-tune) and uses that run's pairs. `extra_data` adds the
problems of more stores (with their own pairs, and their own optima for `optimum_weight`).

TEACHER_DIR/distilled/ (DISTILLED_DIR)
    student.json, student.safetensors   the student (student.py)
    pairs/, pairs-extra/    (distillation only) the teacher pairs (pairs.py)
    train_state.*, loss.png (distillation only) for an exact --resume (loop.py)

The guards of loop.py apply: an OUT holding a student or a run is refused unless `overwrite`
(the pairs are kept: they are checked against their identity and reused); `resume` needs a run
or pairs in OUT and the run's settings (only `steps` may change); the batch's measured memory
must fit; a non-finite loss, gradient or weight stops the run and keeps the last checkpoint.
"""

from __future__ import annotations

import json
from dataclasses import KW_ONLY, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from ..errors import UserError
from ..models import DISTILLED_DIR, STUDENT_JSON, STUDENT_WEIGHTS
from ..sampling_plan import LAND_STEPS
from .checkpoint import SHIPPED_MODEL
from .loop import (LOSS_PLOT, RESUME_MAY_CHANGE, TRAIN_JSON, TRAIN_WEIGHTS, RunConfig, TrainingRun,
                   mean_over_chunks, read_training_state, torch_device)
from .pairs import PAIR_SETTINGS, PairCache, Pairs, check_same_run, holds_pairs
from .representation import N_CHANNELS, TF_ROW
from .student import build_student, read_student_weights, save_student, student_forward, weights_sha256

__all__ = ["DISTILLED_DIR", "DefectLoss", "DistillConfig", "Distiller", "student_forward"]

DISTILL_OUTPUTS = (STUDENT_JSON, STUDENT_WEIGHTS, TRAIN_JSON, TRAIN_WEIGHTS, LOSS_PLOT)  # what save() writes
# beyond train's: the teacher and the extra stores are checked by content (weights hash, fingerprints)
DISTILL_MAY_CHANGE = RESUME_MAY_CHANGE | {"teacher", "extra_data"}


@dataclass(frozen=True)
class DistillConfig(RunConfig):
    """`data`: the teacher's training store (its problems are the conditions); the optimizer
    run's settings are RunConfig's (batch 256, val_size 2048 and AdamW's weight decay 0.01 here)."""

    teacher: str | None = None  # MODEL_DIR of the energy model (None: the shipped one)
    out: str | None = None  # None: TEACHER/distilled, where TrajDiffuser.load finds it
    teacher_steps: int = LAND_STEPS  # DDIM steps of the teacher map (evenly spaced, unguided; land's count)
    noises: int = 8  # start noises per problem
    problems: int | None = None  # the store's first N feasible problems (None: all)
    chunk: int = 64  # problems per pair file
    physics: float = 0.0  # weight of the dynamics-defect loss on the student's samples (0: off)
    t_f_weight: float = 1.0  # weight of the t_f row in the MSE to the teacher (the defect pulls on it)
    init_from: str | None = None  # a distilled dir of the same teacher: its student starts the run, its pairs serve
    optimum_weight: float = 0.0  # weight of the MSE to the optimizer's solution of the pair's problem (0: off)
    # weight of the t_f row in that MSE (None: t_f_weight, as in the MSE to the teacher): the
    # optimum's t_f is the one to learn where the teacher's is biased
    optimum_t_f_weight: float | None = None
    # more stores whose problems join the pairs (a region of the problem space `data` rarely
    # reaches); their pairs are drawn into OUT/pairs-extra/<store fingerprint>/
    extra_data: tuple[str, ...] = ()
    _: KW_ONLY
    batch: int = 256
    val_size: int = 2048
    weight_decay: float = 0.01  # torch's AdamW default, which distillation has always used

    def out_dir(self) -> Path:
        """Where the run writes: `out`, or by default TEACHER/distilled (where load_student finds it)."""
        return Path(self.out) if self.out is not None else (
            Path(self.teacher) if self.teacher is not None else SHIPPED_MODEL) / DISTILLED_DIR

    def run_identity(self) -> dict[str, Any]:
        """What a resumed training run must agree on beyond the pairs."""
        return {name: getattr(self, name) for name in RUN_IDENTITY_FIELDS}

    def pair_identity(self) -> dict[str, Any]:
        """What the pairs depend on: a resumed run must agree on all of these."""
        return {name: getattr(self, name) for name in PAIR_SETTINGS}


RUN_IDENTITY_FIELDS = ("physics", "t_f_weight", "init_from", "optimum_weight", "optimum_t_f_weight")
# a run saved before these settings existed had their defaults
RUN_IDENTITY_DEFAULTS = {**{f.name: f.default for f in fields(DistillConfig) if f.name in RUN_IDENTITY_FIELDS},
                         "extra_fingerprints": []}


class DefectLoss:
    """Mean squared dynamics defect of scaled samples (N, 18, K), each state group in units of
    the straight-line guess's mean per-node defect on (up to N_REFERENCE) training problems."""

    N_REFERENCE = 256
    SUBSTEPS = 3  # RK4 steps per interval: 3 is within 2.4e-5 of 16 on student samples (4: 7.6e-6)
    T_F_FLOOR = 0.1  # a sample's t_f below this is propagated at this (the clip keeps it positive)

    def __init__(self, scaler, problems: list, device: torch.device) -> None:
        from ..torch_dynamics import Dynamics6DoF
        from ..evaluate.metrics import STATE_GROUPS, group_violations, node_defects, straight_line_guess
        from ..layout import GROUPS, N_STATE

        reference = problems[: self.N_REFERENCE]
        means = {g: [] for g in STATE_GROUPS}
        for p in reference:
            guess = straight_line_guess(p)
            for g, v in group_violations(node_defects(guess.z, guess.t_f, p)).items():
                means[g].append(float(np.mean(v)))
        self.group_scales = {g: float(np.mean(v)) for g, v in means.items()}
        row_scale = np.ones(N_STATE)
        for g in STATE_GROUPS:
            row_scale[GROUPS[g]] = self.group_scales[g]
        self._row_scale = torch.as_tensor(row_scale, dtype=torch.float32, device=device).view(1, -1, 1)
        self._scaler = scaler
        self._dynamics = Dynamics6DoF(reference[0])  # the constants (g, J, r_T, alpha) of the store

    def per_sample(self, x: torch.Tensor, first_interval_weight: float = 1.0) -> torch.Tensor:
        """(N,) mean squared normalized defect of each sample; the first interval (from the
        inpainted initial state) weighted by `first_interval_weight` (a weighted mean)."""
        from ..torch_dynamics import interval_defects

        z, t_f = self._scaler.decode_differentiable(x)
        d = interval_defects(z, t_f.clamp(min=self.T_F_FLOOR), self._dynamics, substeps=self.SUBSTEPS) / self._row_scale
        per_interval = (d ** 2).mean(dim=1)  # (N, K-1)
        if first_interval_weight == 1.0:
            return per_interval.mean(dim=1)
        w = torch.ones(per_interval.shape[1], dtype=per_interval.dtype, device=per_interval.device)
        w[0] = first_interval_weight
        return (per_interval * w).sum(dim=1) / w.sum()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        from ..torch_dynamics import interval_defects

        z, t_f = self._scaler.decode_differentiable(x)
        d = interval_defects(z, t_f.clamp(min=self.T_F_FLOOR), self._dynamics, substeps=self.SUBSTEPS) / self._row_scale
        return (d ** 2).mean()


class Distiller(TrainingRun):
    """Makes the teacher's pairs (resumable by chunk), then trains the student to config.steps
    in the training loop of loop.py."""

    OUTPUTS = DISTILL_OUTPUTS
    WHAT = "distillation run"
    LOSS_LABEL = "distillation loss (scaled MSE)"

    def __init__(self, config: DistillConfig, resume: bool = False, overwrite: bool = False) -> None:
        """`resume`: continue the run in OUT; `overwrite`: replace the student and run there (at
        the first checkpoint). Without either, an OUT holding one is refused."""
        from .checkpoint import load_model
        from ..dataset import TrajectoryStore

        out = config.out_dir()
        self._open_output(config, out, resume=resume, overwrite=overwrite,
                          resumable=(out / TRAIN_JSON).is_file() or holds_pairs(out),
                          inputs=(config.data, *config.extra_data))
        self.teacher_dir = Path(config.teacher) if config.teacher is not None else SHIPPED_MODEL
        self.teacher = load_model(self.teacher_dir)
        self.store = TrajectoryStore.open(config.data)
        self.cache = PairCache(self.teacher, weights_sha256(self.teacher_dir), self.store,
                               [TrajectoryStore.open(path) for path in config.extra_data], out,
                               config.pair_identity(),
                               init_from=Path(config.init_from) if config.init_from is not None else None)
        self.identity, self.pairs_dir, self.sources = self.cache.identity, self.cache.pairs_dir, self.cache.sources
        # the run's identity beyond the pairs: the extra stores by content (their paths may move)
        self.run_identity = {**config.run_identity(),
                             "extra_fingerprints": [src.identity["dataset_fingerprint"] for src in self.sources[1:]]}
        state = read_training_state(out) if resume else None
        if state is not None:
            stored = state["json"].get("identity", {})
            check_same_run(out, stored, self.identity)
            check_same_run(out, stored, self.run_identity, RUN_IDENTITY_DEFAULTS)
            self._resumed_settings(state, DISTILL_MAY_CHANGE)
        self.cache.select_problems()
        self.index, self.problems = self.sources[0].index, self.sources[0].problems
        self.device = torch_device(config.device)
        self.cfg = self.teacher.config
        self._build(lambda: self._student(state is None), state)
        self.mask = torch.as_tensor(self.teacher.scaler.boundary(self.problems[:1])[0], device=self.device)
        self.defects = DefectLoss(self.teacher.scaler, self.problems, self.device) if config.physics > 0 else None
        self.train: Pairs | None = None
        self.val: Pairs | None = None
        self._check_memory()  # before the pairs are drawn

    def _student(self, new: bool) -> nn.Module:
        net = build_student(self.cfg).to(self.device)
        if self.config.init_from is not None and new:
            net.load_state_dict(self._initial_weights(Path(self.config.init_from)), strict=True)
        return net

    def _initial_weights(self, init_from: Path) -> dict[str, torch.Tensor]:
        """The student weights of an earlier run of the same teacher (a fine-tune starts there)."""
        path = init_from / STUDENT_JSON
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UserError(f"--init-from {init_from}: no readable {STUDENT_JSON} ({exc})") from None
        if (doc.get("teacher") or {}).get("sha256") != self.identity["teacher_sha256"]:
            raise UserError(f"--init-from {init_from}: that student was distilled from another teacher")
        return read_student_weights(init_from / STUDENT_WEIGHTS)[0]

    # --- pairs ---------------------------------------------------------------------------
    def make_pairs(self, progress: Callable[[int, int], None] | None = None) -> None:
        """Every chunk of teacher pairs not on disk yet (pairs.PairCache.make)."""
        self.cache.make(progress)

    def load_pairs(self) -> None:
        self.train, self.val = self.cache.load(self.device, with_optima=self.config.optimum_weight > 0)

    # --- the model's parts of the training loop ------------------------------------------
    def loss_on(self, net: nn.Module, pairs: Pairs) -> torch.Tensor:
        """Mean squared error to the teacher's sample over the entries that are not inpainted,
        plus `optimum_weight` x the same to the optimizer's solution (pairs that have one), plus
        `physics` x the sample's mean squared dynamics defect (DefectLoss)."""
        x = torch.where(self.mask, pairs.values, pairs.x_T)
        pred = student_forward(net, x, pairs.cond)
        weight = self._entry_weights(pred, self.config.t_f_weight)
        loss = ((pred - pairs.x0) ** 2 * weight).sum() / weight.sum()
        if self.config.optimum_weight > 0 and pairs.has_optimum.any():
            t_f_weight = self.config.optimum_t_f_weight
            w_opt = self._entry_weights(pred, self.config.t_f_weight if t_f_weight is None else t_f_weight)
            w_opt = w_opt * pairs.has_optimum.view(-1, 1, 1).float()
            loss = loss + self.config.optimum_weight * ((pred - pairs.optimum) ** 2 * w_opt).sum() / w_opt.sum()
        if self.defects is not None:
            sample = torch.where(self.mask, pairs.values, self.teacher.scaler.clip_x0()(pred))  # as draw() returns it
            loss = loss + self.config.physics * self.defects(sample)
        return loss

    def _entry_weights(self, like: torch.Tensor, t_f_weight: float) -> torch.Tensor:
        """Weights of the MSE's entries: 1 where the student draws (not inpainted), the t_f row
        t_f_weight-fold."""
        weight = (~self.mask).float().expand_as(like)
        if t_f_weight != 1.0:
            weight = weight.clone()
            weight[:, TF_ROW] *= t_f_weight
        return weight

    def _probe_step(self, n: int) -> None:
        """The loss and weight gradients of a training step on n made-up pairs (memory
        measurement: touches no weight, gradient buffer or random state of the run)."""
        x = torch.randn((n, N_CHANNELS, self.teacher.K), generator=torch.Generator().manual_seed(0)).to(self.device)
        cond = torch.zeros((n, self.cfg.n_cond), device=self.device)
        has = torch.ones(n, dtype=torch.bool, device=self.device) if self.config.optimum_weight > 0 else None
        pairs = Pairs(x, cond, x.clone(), x.clone(), x.clone() if has is not None else None, has)
        loss = self.loss_on(self.net, pairs)
        torch.autograd.grad(loss, [p for p in self.net.parameters() if p.requires_grad])

    @property
    def n_train(self) -> int:
        return len(self.train)

    def batch_loss(self, idx: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        return self.loss_on(self.net, self.train.take(idx))

    def validation_loss(self) -> float:
        n = min(self.config.val_size, len(self.val))
        net = self.ema.module.eval()
        with torch.no_grad():
            return mean_over_chunks(n, 512, lambda sl: self.loss_on(net, self.val.take(sl)))

    def run(self, progress: Callable[[int, int, float, float | None], None] | None = None,
            stop_after: int | None = None) -> dict[str, Any]:
        """Train to config.steps (or `stop_after` more steps), checkpointing; needs the pairs."""
        if self.train is None:
            self.load_pairs()
        return super().run(progress, stop_after)

    def summary(self) -> dict[str, Any]:
        return {"pairs_train": len(self.train), "pairs_val": len(self.val)}

    def save_files(self, train_meta: dict[str, Any]) -> dict[str, Any]:
        """The EMA student (student.py), with its teacher, data and training summary."""
        meta = {"teacher": {"sha256": self.identity["teacher_sha256"], "sampler": "ddim",
                            "steps": self.config.teacher_steps, "path": str(self.teacher_dir)},
                "dataset": {"path": str(self.config.data), "fingerprint": self.identity["dataset_fingerprint"],
                            "problems": len(self.problems),
                            "extra": [{"path": str(src.store.path), "fingerprint": src.identity["dataset_fingerprint"],
                                       "problems": len(src.problems)} for src in self.sources[1:]]},
                "train": train_meta,
                "optimum_weight": self.config.optimum_weight,
                "optimum_t_f_weight": self.config.optimum_t_f_weight,
                "physics": None if self.defects is None else {"weight": self.config.physics,
                                                              "t_f_weight": self.config.t_f_weight,
                                                              "group_scales": self.defects.group_scales}}
        save_student(self.out, self.ema.module, self.cfg, meta, self.teacher.scaler)
        return {"identity": {**self.identity, **self.run_identity}}
