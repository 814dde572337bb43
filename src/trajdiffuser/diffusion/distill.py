"""One-step distillation of TrajDiffuser's few-step sampler, for the warm starts of `land`.

Why: the energy parameterization makes every network evaluation a forward and a backward
pass, and DDIM needs several: 8 warm starts x 5 steps cost ~0.045 s on the 2-core CPU, as much
as a warm-started solve saves over a cold one (docs/benchmarks.md, "Does the warm start pay?").

What: a student network S (the teacher's backbone, read as an image-to-image map, no energy)
learns the teacher's deterministic DDIM map from the start noise to the sample, for the
problem's condition and boundary values (knowledge distillation, Luhman & Luhman 2021):

    S(inpaint(x_T), c)  ~  DDIM_teacher(x_T; c, boundary values)     (scaled image space)

so a draw is one forward pass without gradients. The pairs come from the problems of the
teacher's training store (problems whose index is a multiple of `val_every_index` are the
validation set, as in training), `noises` start noises each.

The student is not an energy: composition (compose/) still samples the teacher. Its samples
are judged like the teacher's, by the warm starts they give (`bench warmstart`).

Physics (`physics` > 0, beyond plain distillation): the student's own samples also pay for
their dynamics defects, d_k = x_{k+1} - F(x_k, u_k, u_{k+1}; t_f) through the 6-DoF equations
of motion in torch (compose/dynamics.py), each state group measured in units of the mean
defect of the straight-line guess on the training problems (the yardstick of the sample
metrics). The teacher samples from noised data and leaves defects as large as a straight
line's (docs/benchmarks.md); the student is trained on its samples, so it can be taught to
close them. `optimum_weight` > 0 adds the MSE to the optimizer's solution of the pair's
problem, where the training store has one: the teacher's samples are not on the dynamics, so
the defect alone pulls the student away from them to the nearest trajectory that is, not to
the optimum; the optimum is on the dynamics, so the two terms agree. `init_from` starts the
student from an earlier run's (a fine-tune) and uses that run's pairs. `extra_data` adds the
problems of more stores (with their own pairs, and their own optima for `optimum_weight`).

TEACHER_DIR/distilled/ (DISTILLED_DIR)
    student.json, student.safetensors   EMA weights, network config, the teacher's weights
                                        hash, the teacher map (DDIM steps), training summary
    pairs/chunk_NNNNN.npz   (distillation only) teacher pairs, one file per chunk of problems:
                            an interrupted run keeps every finished chunk
    pairs-extra/FPR/        the same, for the problems of each --extra-data store
    train_state.*, loss.png (distillation only) for an exact --resume

The guards of diffusion/train.py apply here too: an OUT holding a student or a run is refused
unless `overwrite` (the pairs are kept: they are checked against their identity and reused);
`resume` needs a run or pairs in OUT and the run's settings (only `steps` may change); the
batch's measured memory must fit; a non-finite loss, gradient or weight stops the run and keeps
the last checkpoint.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from .. import __version__
from ..errors import UserError
from ..layout import save_npz_atomic
from ..models import DISTILLED_DIR, STUDENT_JSON, STUDENT_WEIGHTS
from ..signals import stop_signals_as_interrupt
from .checkpoint import MODEL_WEIGHTS, SHIPPED_MODEL, ModelError, read_weights, write_json_atomic
from .networks import BACKBONES, NetConfig, cpu_kernels_for
from .representation import N_CHANNELS, N_COND, TF_ROW, limits_of
from .samplers import sample_ddim
from .train import (LOSS_PLOT, RESUME_MAY_CHANGE, TRAIN_JSON, TRAIN_WEIGHTS, check_batch_memory, check_finite_step,
                    check_finite_weights, check_output_dir, check_resumed_config, check_run_settings, cosine_lr,
                    plot_loss_curve, read_training_state, replace_outputs, restore_training_state, run_steps,
                    save_training_state, torch_device)

FORMAT = "trajdiffuser.distilled"
FORMAT_VERSION = 1
DISTILL_OUTPUTS = (STUDENT_JSON, STUDENT_WEIGHTS, TRAIN_JSON, TRAIN_WEIGHTS, LOSS_PLOT)  # what save() writes
# beyond train's: the teacher and the extra stores are checked by content (weights hash, fingerprints)
DISTILL_MAY_CHANGE = RESUME_MAY_CHANGE | {"teacher", "extra_data"}


@dataclass(frozen=True)
class DistillConfig:
    data: str  # the teacher's training store: its problems are the conditions
    teacher: str | None = None  # MODEL_DIR of the energy model (None: the shipped one)
    out: str | None = None  # None: TEACHER/distilled, where TrajDiffuser.load finds it
    teacher_steps: int = 5  # DDIM steps of the teacher map (land's default)
    noises: int = 8  # start noises per problem
    problems: int | None = None  # the store's first N feasible problems (None: all)
    steps: int = 20000
    batch: int = 256
    lr: float = 1e-3
    lr_min_fraction: float = 0.05
    ema_decay: float = 0.999
    val_every_index: int = 20
    val_size: int = 2048
    eval_every: int = 250
    checkpoint_every: int = 500
    chunk: int = 64  # problems per pair file
    seed: int = 0
    device: str = "cpu"
    physics: float = 0.0  # weight of the dynamics-defect loss on the student's samples (0: off)
    t_f_weight: float = 1.0  # weight of the t_f row in the MSE to the teacher (the defect pulls on it)
    init_from: str | None = None  # a distilled dir of the same teacher: its student starts the run, its pairs serve
    optimum_weight: float = 0.0  # weight of the MSE to the optimizer's solution of the pair's problem (0: off)
    # more stores whose problems join the pairs (a region of the problem space `data` rarely
    # reaches); their pairs are drawn into OUT/pairs-extra/<store fingerprint>/
    extra_data: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_run_settings(self)

    def out_dir(self) -> Path:
        """Where the run writes: `out`, or by default TEACHER/distilled (where load_student finds it)."""
        return Path(self.out) if self.out is not None else (
            Path(self.teacher) if self.teacher is not None else SHIPPED_MODEL) / DISTILLED_DIR

    def run_identity(self) -> dict[str, Any]:
        """What a resumed training run must agree on beyond the pairs."""
        return {name: getattr(self, name) for name in RUN_IDENTITY_FIELDS}

    # what the pairs depend on: a resumed run must agree on all of these
    def pair_identity(self) -> dict[str, Any]:
        return {"teacher_steps": self.teacher_steps, "noises": self.noises, "problems": self.problems,
                "chunk": self.chunk, "seed": self.seed, "val_every_index": self.val_every_index}


class DistilledSampler:
    """The student: one forward pass from start noise to sample (scaled image space)."""

    def __init__(self, net: nn.Module, meta: dict[str, Any]) -> None:
        self.net = net.eval()
        self.meta = meta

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
    return hashlib.sha256((model_dir / MODEL_WEIGHTS).read_bytes()).hexdigest()


# --- checkpoints ----------------------------------------------------------------------------

def save_student(out: Path, net: nn.Module, cfg: NetConfig, meta: dict[str, Any]) -> None:
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (STUDENT_WEIGHTS + ".tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}, str(tmp))
    tmp.replace(out / STUDENT_WEIGHTS)
    write_json_atomic(out / STUDENT_JSON, {"format": FORMAT, "format_version": FORMAT_VERSION,
                                           "code_version": __version__, "net": cfg.to_dict(), **meta})


def load_student(model_dir: Path) -> DistilledSampler | None:
    """The distilled sampler of the model in `model_dir`, or None if it has none. One whose
    teacher weights differ from the model's is refused: it would draw another model's samples."""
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
    teacher = doc.get("teacher") or {}
    if teacher.get("sha256") != weights_sha256(model_dir):
        raise ModelError(f"{out}: was distilled from other teacher weights than {model_dir / MODEL_WEIGHTS}; "
                         f"run `trajdiffuser distill` again or remove {out}")
    try:
        cfg = NetConfig.from_dict(doc["net"])
        net = build_student(cfg)
        net.load_state_dict(read_weights(out / STUDENT_WEIGHTS), strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{out}: the weights do not match the distilled sampler's description ({first})") from None
    return DistilledSampler(net, doc)


# --- the teacher's pairs --------------------------------------------------------------------

def teacher_pairs(teacher, problems: list, noises: int, steps: int, generator: torch.Generator) -> dict[str, np.ndarray]:
    """`noises` (start noise, teacher sample) pairs per problem, scaled, float32; the boundary
    values and conditions the teacher saw are kept with them."""
    reps = [p for p in problems for _ in range(noises)]
    scaler = teacher.scaler
    cond = scaler.condition(limits_of(reps))
    mask, values = scaler.boundary(reps)
    x_T = torch.randn((len(reps), N_CHANNELS, teacher.K), generator=generator)
    x0 = sample_ddim(teacher.eps_fn(cond), x_T, teacher.schedule, steps=steps, generator=generator,
                     inpaint=lambda x: torch.where(mask, values, x), clip_x0=scaler.clip_x0())
    return {"x_T": x_T.numpy(), "cond": cond.numpy(), "values": values.numpy(), "x0": x0.detach().numpy()}


@dataclass
class Pairs:
    x_T: torch.Tensor
    cond: torch.Tensor
    values: torch.Tensor
    x0: torch.Tensor
    optimum: torch.Tensor | None = None  # the optimizer's solution of the pair's problem (scaled)
    has_optimum: torch.Tensor | None = None  # (N,) bool: the problem converged in the store

    def __len__(self) -> int:
        return len(self.x_T)

    def take(self, idx) -> "Pairs":
        optimum = None if self.optimum is None else self.optimum[idx]
        has = None if self.has_optimum is None else self.has_optimum[idx]
        return Pairs(self.x_T[idx], self.cond[idx], self.values[idx], self.x0[idx], optimum, has)

    @staticmethod
    def concatenate(parts: list["Pairs"]) -> "Pairs":
        if len(parts) == 1:
            return parts[0]
        cat = lambda name: None if getattr(parts[0], name) is None else torch.cat([getattr(p, name) for p in parts])  # noqa: E731
        return Pairs(*(cat(f.name) for f in fields(Pairs)))


def _pairs_of(run: Path) -> Path:
    """The pairs of a distill run: its own, or those of the run it was fine-tuned from."""
    seen = set()
    while not (run / "pairs").is_dir() and run not in seen:
        seen.add(run)
        try:
            source = json.loads((run / STUDENT_JSON).read_text())["train"]["config"]["init_from"]
        except (OSError, ValueError, KeyError, TypeError):
            break
        if source is None:
            break
        run = Path(source)
    return run / "pairs"


class DefectLoss:
    """Mean squared dynamics defect of scaled samples (N, 18, K), each state group in units of
    the straight-line guess's mean per-node defect on (up to N_REFERENCE) training problems."""

    N_REFERENCE = 256
    SUBSTEPS = 3  # RK4 steps per interval: 3 is within 2.4e-5 of 16 on student samples (4: 7.6e-6)
    T_F_FLOOR = 0.1  # a sample's t_f below this is propagated at this (the clip keeps it positive)

    def __init__(self, scaler, problems: list, device: torch.device) -> None:
        from ..compose.dynamics import Dynamics6DoF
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

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        from ..compose.dynamics import interval_defects

        z, t_f = self._scaler.decode_differentiable(x)
        d = interval_defects(z, t_f.clamp(min=self.T_F_FLOOR), self._dynamics, substeps=self.SUBSTEPS) / self._row_scale
        return (d ** 2).mean()


# --- the distillation run -------------------------------------------------------------------

RUN_IDENTITY_FIELDS = ("physics", "t_f_weight", "init_from", "optimum_weight")
# a run saved before these settings existed had their defaults
RUN_IDENTITY_DEFAULTS = {**{f.name: f.default for f in fields(DistillConfig) if f.name in RUN_IDENTITY_FIELDS},
                         "extra_fingerprints": []}


@dataclass
class _PairSource:
    """One store whose problems condition pairs, and where those pairs are kept."""

    store: Any  # dataset.TrajectoryStore
    pairs_dir: Path
    identity: dict[str, Any]  # what its pairs depend on (checked against pairs_dir/identity.json)
    index: np.ndarray | None = None  # the problems' indices in the store, in chunk order
    problems: list | None = None


class Distiller:
    """Makes the teacher's pairs (resumable by chunk), then trains the student to
    config.steps with EMA, validation and exact resume, like diffusion/train.py's Trainer."""

    def __init__(self, config: DistillConfig, resume: bool = False, overwrite: bool = False) -> None:
        """`resume`: continue the run in OUT; `overwrite`: replace the student and run there (at
        the first checkpoint). Without either, an OUT holding one is refused."""
        from .checkpoint import load_model
        from ..dataset import TrajectoryStore

        self.config = config
        self.teacher_dir = Path(config.teacher) if config.teacher is not None else SHIPPED_MODEL
        self.out = config.out_dir()
        resumable = ((self.out / TRAIN_JSON).is_file() or any((self.out / "pairs").glob("chunk_*.npz"))
                     or any((self.out / "pairs-extra").glob("*/chunk_*.npz")))
        self._replace = check_output_dir(self.out, DISTILL_OUTPUTS, resume=resume, overwrite=overwrite,
                                         resumable=resumable, what="distillation run")
        self.teacher = load_model(self.teacher_dir)
        self.pairs_dir = _pairs_of(Path(config.init_from)) if config.init_from is not None else self.out / "pairs"
        store = TrajectoryStore.open(config.data)
        self.store = store
        teacher_sha = weights_sha256(self.teacher_dir)
        self.identity = {"teacher_sha256": teacher_sha, "dataset_fingerprint": store.fingerprint(),
                         **config.pair_identity()}
        self.sources = [_PairSource(store, self.pairs_dir, self.identity)]
        for path in config.extra_data:
            extra = TrajectoryStore.open(path)
            fpr = extra.fingerprint()
            self.sources.append(_PairSource(extra, self.out / "pairs-extra" / fpr[:16],
                                            {"teacher_sha256": teacher_sha, "dataset_fingerprint": fpr,
                                             **config.pair_identity()}))
        # the run's identity beyond the pairs: the extra stores by content (their paths may move)
        self.run_identity = {**config.run_identity(),
                             "extra_fingerprints": [src.identity["dataset_fingerprint"] for src in self.sources[1:]]}
        state = read_training_state(self.out) if resume else None
        self.steps_changes: list[dict[str, int]] = []
        if state is not None:
            stored = state["json"].get("identity", {})
            self._check_same_run(stored)
            self._check_same_run(stored, self.run_identity, RUN_IDENTITY_DEFAULTS)
            self.steps_changes = check_resumed_config(self.out, state["json"], config, DISTILL_MAY_CHANGE)
        for src in self.sources:
            src.index, src.problems = self._feasible_problems(src)
        self.index, self.problems = self.sources[0].index, self.sources[0].problems
        self.device = torch_device(config.device)
        self.cfg = self.teacher.config
        torch.manual_seed(config.seed)
        self.net = build_student(self.cfg).to(self.device)
        if config.init_from is not None and state is None:
            self.net.load_state_dict(self._initial_weights(Path(config.init_from)), strict=True)
        self.ema = AveragedModel(self.net, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=config.lr)
        self.mask = torch.as_tensor(self.teacher.scaler.boundary(self.problems[:1])[0], device=self.device)
        self.defects = DefectLoss(self.teacher.scaler, self.problems, self.device) if config.physics > 0 else None
        self.step = 0
        self.saved_step: int | None = None  # the step of the checkpoint on disk (None: none yet)
        self.history: list[dict[str, float]] = []
        self.train: Pairs | None = None
        self.val: Pairs | None = None
        if state is not None:
            restore_training_state(state, self.net, self.ema, self.opt)
            self.step, self.history = int(state["json"]["step"]), list(state["json"]["history"])
            self.saved_step = self.step
        check_batch_memory(self._probe_step, config.batch, self.device)  # before the pairs are drawn

    def _check_same_run(self, stored: dict[str, Any], now: dict[str, Any] | None = None,
                        defaults: dict[str, Any] | None = None) -> None:
        now, defaults = now or self.identity, defaults or {}
        differ = [k for k, v in now.items() if stored.get(k, defaults.get(k)) != v]
        if differ:
            raise UserError(f"{self.out}: the run there was made with other "
                            + ", ".join(f"{k} ({stored.get(k, defaults.get(k))!r}, now {now[k]!r})" for k in differ)
                            + "; use the same teacher, data, pair and physics settings, or another --out")

    def _initial_weights(self, init_from: Path) -> dict[str, torch.Tensor]:
        """The student weights of an earlier run of the same teacher (a fine-tune starts there)."""
        path = init_from / STUDENT_JSON
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UserError(f"--init-from {init_from}: no readable {STUDENT_JSON} ({exc})") from None
        if (doc.get("teacher") or {}).get("sha256") != self.identity["teacher_sha256"]:
            raise UserError(f"--init-from {init_from}: that student was distilled from another teacher")
        return read_weights(init_from / STUDENT_WEIGHTS)

    def _feasible_problems(self, src: _PairSource) -> tuple[np.ndarray, list]:
        """The problems the pairs are drawn for, in chunk order. The list is saved with the pairs'
        identity when the first chunk is written and read back from there afterwards, so that a
        later change of what counts as infeasible (feasibility.py) cannot remap chunks to other
        problems. Pairs saved without the list were drawn when T/W >= 1 was the only test."""
        index = src.store.read(None, fields=["index"])["index"]
        problems = src.store.problems(None)
        saved = self._saved_pair_identity(src)
        if saved is not None and "problem_indices" in saved:
            position = {int(i): k for k, i in enumerate(index)}
            keep = [position[int(i)] for i in saved["problem_indices"]]
        else:
            feasible = ((lambda p: p.thrust_to_weight >= 1.0) if saved is not None
                        else (lambda p: p.infeasibility_reason() is None))
            keep = [i for i, p in enumerate(problems) if feasible(p) and p.K == self.teacher.K]
            if self.config.problems is not None:
                keep = keep[: self.config.problems]
        if len(keep) < 2:
            raise UserError(f"{src.store.path}: needs at least 2 feasible problems with K = {self.teacher.K}, has {len(keep)}")
        return index[keep], [problems[i] for i in keep]

    # --- pairs ---------------------------------------------------------------------------
    def n_chunks(self, src: _PairSource) -> int:
        return -(-len(src.problems) // self.config.chunk)

    @staticmethod
    def _chunk_path(src: _PairSource, c: int) -> Path:
        return src.pairs_dir / f"chunk_{c:05d}.npz"

    def make_pairs(self, progress: Callable[[int, int], None] | None = None) -> None:
        """Every chunk of teacher pairs not on disk yet (each chunk from its own seeded
        generator, so the pairs do not depend on where a run was interrupted)."""
        cfg = self.config
        total, done = sum(self.n_chunks(src) for src in self.sources), 0
        with stop_signals_as_interrupt():
            for k, src in enumerate(self.sources):
                src.pairs_dir.mkdir(parents=True, exist_ok=True)
                self._write_identity_if_new(src)
                for c in range(self.n_chunks(src)):
                    path = self._chunk_path(src, c)
                    if not path.is_file():
                        sl = slice(c * cfg.chunk, (c + 1) * cfg.chunk)
                        # the base store's chunks keep their seeds; each extra store's have their own
                        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + c + k * 1_000_000_007)
                        arrays = teacher_pairs(self.teacher, src.problems[sl], cfg.noises, cfg.teacher_steps, g)
                        arrays["index"] = np.repeat(src.index[sl], cfg.noises)
                        save_npz_atomic(path, **arrays)
                    done += 1
                    if progress:
                        progress(done, total)

    @staticmethod
    def _saved_pair_identity(src: _PairSource) -> dict[str, Any] | None:
        path = src.pairs_dir / "identity.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def _write_identity_if_new(self, src: _PairSource) -> None:
        saved = self._saved_pair_identity(src)
        if saved is not None:
            self._check_same_run(saved, src.identity)
        else:
            write_json_atomic(src.pairs_dir / "identity.json",
                              {**src.identity, "problem_indices": [int(i) for i in src.index]})

    def load_pairs(self) -> None:
        every = [self._load_source(src) for src in self.sources]
        self.train = Pairs.concatenate([train for train, _ in every])
        self.val = Pairs.concatenate([val for _, val in every])

    def _load_source(self, src: _PairSource) -> tuple["Pairs", "Pairs"]:
        """One store's pairs, split into training and validation by problem index."""
        parts = []
        for c in range(self.n_chunks(src)):
            try:
                with np.load(self._chunk_path(src, c), allow_pickle=False) as f:
                    parts.append({k: f[k] for k in ("x_T", "cond", "values", "x0", "index")})
            except (OSError, ValueError, KeyError) as exc:
                raise ModelError(f"{self._chunk_path(src, c)}: unreadable teacher pairs ({exc}); remove it and "
                                 f"rerun to regenerate it") from None
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        pair_index = arrays.pop("index")
        is_val = pair_index % self.config.val_every_index == 0
        if is_val.all() or not is_val.any():  # tiny runs: keep at least one pair of each
            is_val = np.zeros(len(is_val), bool)
            is_val[0] = True
        tensors = {k: torch.as_tensor(v, device=self.device) for k, v in arrays.items()}
        if self.config.optimum_weight > 0:
            tensors["optimum"], tensors["has_optimum"] = self._optima_of(src.store, pair_index)
        every = Pairs(**tensors)
        return (every.take(torch.as_tensor(~is_val, device=self.device)),
                every.take(torch.as_tensor(is_val, device=self.device)))

    def _optima_of(self, store, pair_index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The scaled optimizer solution of each pair's problem (zeros where it did not converge)."""
        done = store.read("converged", fields=["index", "z", "t_f"])
        row = {int(i): k for k, i in enumerate(done["index"])}
        where = np.array([row.get(int(i), -1) for i in pair_index])
        has = where >= 0
        optimum = torch.zeros((len(pair_index), N_CHANNELS, self.teacher.K), dtype=torch.float32)
        if has.any():
            optimum[torch.as_tensor(has)] = self.teacher.scaler.encode(done["z"][where[has]], done["t_f"][where[has]])
        return optimum.to(self.device), torch.as_tensor(has, device=self.device)

    # --- training ------------------------------------------------------------------------
    def loss_on(self, net: nn.Module, pairs: Pairs) -> torch.Tensor:
        """Mean squared error to the teacher's sample over the entries that are not inpainted,
        plus `optimum_weight` x the same to the optimizer's solution (pairs that have one), plus
        `physics` x the sample's mean squared dynamics defect (DefectLoss)."""
        x = torch.where(self.mask, pairs.values, pairs.x_T)
        pred = student_forward(net, x, pairs.cond)
        weight = (~self.mask).float().expand_as(pred)
        if self.config.t_f_weight != 1.0:
            weight = weight.clone()
            weight[:, TF_ROW] *= self.config.t_f_weight
        loss = ((pred - pairs.x0) ** 2 * weight).sum() / weight.sum()
        if self.config.optimum_weight > 0 and pairs.has_optimum.any():
            w_opt = weight * pairs.has_optimum.view(-1, 1, 1).float()
            loss = loss + self.config.optimum_weight * ((pred - pairs.optimum) ** 2 * w_opt).sum() / w_opt.sum()
        if self.defects is not None:
            sample = torch.where(self.mask, pairs.values, self.teacher.scaler.clip_x0()(pred))  # as draw() returns it
            loss = loss + self.config.physics * self.defects(sample)
        return loss

    def _probe_step(self, n: int) -> None:
        """The loss and weight gradients of a training step on n made-up pairs (memory
        measurement: touches no weight, gradient buffer or random state of the run)."""
        x = torch.randn((n, N_CHANNELS, self.teacher.K), generator=torch.Generator().manual_seed(0)).to(self.device)
        cond = torch.zeros((n, N_COND), device=self.device)
        has = torch.ones(n, dtype=torch.bool, device=self.device) if self.config.optimum_weight > 0 else None
        pairs = Pairs(x, cond, x.clone(), x.clone(), x.clone() if has is not None else None, has)
        loss = self.loss_on(self.net, pairs)
        torch.autograd.grad(loss, [p for p in self.net.parameters() if p.requires_grad])

    def train_step(self) -> float:
        """One optimizer step; raises NonFiniteStep (and applies nothing) if the loss or the
        gradient is not finite."""
        cfg = self.config
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.step)
        idx = torch.randint(0, len(self.train), (cfg.batch,), generator=g).to(self.device)
        self.net.train()
        loss = self.loss_on(self.net, self.train.take(idx))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
        check_finite_step(self.step + 1, loss, norm)
        for group in self.opt.param_groups:
            group["lr"] = cosine_lr(self.step, cfg.steps, cfg.lr, cfg.lr_min_fraction)
        self.opt.step()
        self.ema.update_parameters(self.net)
        self.step += 1
        return float(loss.detach())

    def validation_loss(self) -> float:
        n = min(self.config.val_size, len(self.val))
        net = self.ema.module.eval()
        with torch.no_grad():
            return sum(float(self.loss_on(net, self.val.take(slice(s, min(s + 512, n))))) * (min(s + 512, n) - s)
                       for s in range(0, n, 512)) / n

    def run(self, progress: Callable[[int, int, float, float | None], None] | None = None,
            stop_after: int | None = None) -> dict[str, Any]:
        """Train to config.steps (or `stop_after` more steps), checkpointing; needs the pairs."""
        if self.train is None:
            self.load_pairs()
        rate = run_steps(self, progress, stop_after)
        return {"step": self.step, "steps_per_s": rate,
                "val_loss": self.history[-1]["val_loss"] if self.history else None, "pairs_train": len(self.train),
                "pairs_val": len(self.val), "out": str(self.out)}

    def save(self) -> None:
        """Checkpoint: the EMA student, the training state and the loss curve. Weights that are
        not finite are not written (NonFiniteStep): the checkpoint on disk stays the last good one."""
        check_finite_weights(self.step, self.net, self.ema)
        self.out.mkdir(parents=True, exist_ok=True)
        replace_outputs(self._replace)
        self._replace = []
        meta = {"teacher": {"sha256": self.identity["teacher_sha256"], "sampler": "ddim",
                            "steps": self.config.teacher_steps, "path": str(self.teacher_dir)},
                "dataset": {"path": str(self.config.data), "fingerprint": self.identity["dataset_fingerprint"],
                            "problems": len(self.problems),
                            "extra": [{"path": str(src.store.path), "fingerprint": src.identity["dataset_fingerprint"],
                                       "problems": len(src.problems)} for src in self.sources[1:]]},
                "train": {"step": self.step, "val_loss": self.history[-1]["val_loss"] if self.history else None,
                          "config": asdict(self.config), "steps_changes": self.steps_changes},
                "optimum_weight": self.config.optimum_weight,
                "physics": None if self.defects is None else {"weight": self.config.physics,
                                                              "t_f_weight": self.config.t_f_weight,
                                                              "group_scales": self.defects.group_scales}}
        save_student(self.out, self.ema.module, self.cfg, meta)
        save_training_state(self.out, self.net, self.ema, self.opt, {
            "step": self.step, "identity": {**self.identity, **self.run_identity},
            "config": asdict(self.config), "history": self.history, "steps_changes": self.steps_changes})
        plot_loss_curve(self.history, self.out / LOSS_PLOT, ylabel="distillation loss (scaled MSE)")
        self.saved_step = self.step
