"""Training: the denoising loss through the energy gradient, EMA, validation, exact resume.

Every step draws its batch, diffusion steps, noise and condition dropout from a generator
seeded by (seed, step), so a run resumed from a checkpoint continues exactly as if it had
never stopped: same batches, same weights (tests/test_diffusion.py checks it bit for bit).

Conditioning during training mirrors sampling: for a conditioned example the boundary
entries of x_t are replaced by their clean values (inpainting) and the loss is taken over
the other entries only; with probability `cond_dropout` an example is unconditional (no
inpainting, limits zeroed) so the same network also samples as the paper's unconditional
model.

Split: problems whose index is a multiple of `val_every_index` (default 20, i.e. 5 %) are the
validation set; the scaler is fitted on the training split only.

Guards (shared with distill.py), each a one-line UserError before or instead of a bad result:
  * the output directory: an `out` that is a file, or one holding a model or run that the run
    would overwrite, is refused before training unless `overwrite` (the old files are replaced at
    the first checkpoint); `resume` needs a run there to resume;
  * `resume` continues the saved run with its settings: only `steps` may change (the change is
    recorded in the run's `steps_changes`), and the data by content (fingerprint), not by path;
  * memory: one training step's activation memory is measured per example before training
    (`activation_bytes_per_example`); a batch that would need more than BATCH_MEMORY_FRACTION of
    the device's memory is refused, naming the largest batch that fits;
  * divergence: a step whose loss or gradient is not finite is not applied, and weights that are
    not finite are never saved: training stops naming the step and keeps the last checkpoint.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from .. import __version__
from ..signals import stop_signals_as_interrupt
from ..errors import UserError
from ..layout import GROUPS
from ..models import MODEL_JSON, MODEL_WEIGHTS
from .checkpoint import ModelError, save_model, write_json_atomic
from .networks import ARCH_DEFAULTS, EnergyModel, NetConfig
from .representation import LIMIT_FIELDS, TrajectoryScaler, boundary_mask
from .schedule import cosine_schedule

TRAIN_JSON, TRAIN_WEIGHTS = "train_state.json", "train_state.safetensors"
LOSS_PLOT = "loss.png"
TRAIN_OUTPUTS = (MODEL_JSON, MODEL_WEIGHTS, TRAIN_JSON, TRAIN_WEIGHTS, LOSS_PLOT)  # what save() writes
# the settings a resumed run may change: where things are (the data are checked by content),
# the device, bookkeeping, and `steps` (a run may be extended; recorded in steps_changes)
RESUME_MAY_CHANGE = frozenset({"data", "out", "device", "eval_every", "checkpoint_every", "steps"})
# a batch whose measured activation memory exceeds this share of the device's memory is refused
# (the measure counts every tensor autograd keeps, views included: the peak resident memory of a
# training step was 0.7-0.8 of it for both backbones on the CPU)
BATCH_MEMORY_FRACTION = 0.75


@dataclass(frozen=True)
class TrainConfig:
    data: str
    out: str
    arch: str = "unet1d"
    steps: int = 20000
    batch: int = 50
    lr: float = 1e-3
    lr_min_fraction: float = 0.05  # cosine decay of the learning rate down to lr * this
    weight_decay: float = 0.0
    ema_decay: float = 0.999
    cond_dropout: float = 0.1
    val_every_index: int = 20
    val_size: int = 512
    eval_every: int = 250  # steps between validation losses
    checkpoint_every: int = 500
    seed: int = 0
    device: str = "cpu"
    net: dict = field(default_factory=dict)  # overrides of the architecture's NetConfig
    # A model of part of the trajectory (a drag3dof store) shares the scaled space of the model
    # it will be composed with, so it takes that model's scaler: MODEL_DIR, None = the shipped one.
    # A full model fits its own scaler unless this names one (a retrained model that keeps the
    # scaled space of the partial models already trained for it).
    scaler_from: str | None = None

    def __post_init__(self) -> None:
        check_run_settings(self)

    def net_config(self, K: int, rows: tuple[int, ...] | None = None) -> NetConfig:
        if self.arch not in ARCH_DEFAULTS:
            raise UserError(f"--arch '{self.arch}' is not known (allowed: {', '.join(ARCH_DEFAULTS)})")
        base = ARCH_DEFAULTS[self.arch].to_dict()
        return NetConfig.from_dict({**base, **self.net, "K": K, "rows": rows})


# what a resumed run takes from the saved run where it is not told otherwise (saved_settings)
RESUME_TAKES = tuple(f.name for f in fields(TrainConfig) if f.name not in ("data", "out", "device"))


class TrainInterrupted(Exception):
    def __init__(self, step: int) -> None:
        super().__init__(f"interrupted at step {step}")
        self.step = step


@dataclass
class TrainingData:
    x: torch.Tensor  # (N, 18, K) scaled
    cond: torch.Tensor  # (N, 5)
    index: np.ndarray  # problem indices


def load_split(data_path: str, val_every_index: int) -> tuple[dict, dict, dict]:
    """Converged records of the store, split by problem index: (train, val, store identity)."""
    from ..dataset import PROBLEM_COLUMNS, TrajectoryStore

    store = TrajectoryStore.open(data_path)
    rec = store.read("converged", fields=["index", "problem", "z", "t_f"])
    if len(rec["index"]) < 2:
        raise UserError(f"{data_path}: needs at least 2 converged trajectories to train, has {len(rec['index'])}")
    cols = [PROBLEM_COLUMNS.index(f) for f in LIMIT_FIELDS]
    rec["limits"] = rec["problem"][:, cols]
    is_val = rec["index"] % val_every_index == 0
    if is_val.all() or not is_val.any():  # tiny stores: keep at least one of each
        is_val = np.zeros(len(is_val), bool)
        is_val[0] = True
    train = {k: v[~is_val] for k, v in rec.items()}
    val = {k: v[is_val] for k, v in rec.items()}
    identity = {"fingerprint": store.fingerprint(), "root_seed": store.meta.get("root_seed"),
                "n_requested": store.meta.get("n_requested")}
    if store.meta.get("dynamics"):
        identity.update(dynamics=store.meta["dynamics"], rows=list(store.meta["rows"]))
    return train, val, identity


def image_rows(groups: list[str]) -> tuple[int, ...]:
    """Image row indices of layout groups ("r", "v", "T", ...)."""
    return tuple(i for name in groups for i in range(GROUPS[name].start, GROUPS[name].stop))


def _partial_model_scaler(config: TrainConfig) -> TrajectoryScaler:
    from .checkpoint import load_model

    return load_model(config.scaler_from).scaler


def _tensors(split: dict, scaler: TrajectoryScaler, device: str) -> TrainingData:
    # rows a partial model does not define are NaN in its store; they are never read (the
    # network sees cfg.rows only) and are set to the scaled center so no NaN enters a tensor
    x = torch.nan_to_num(scaler.encode(split["z"], split["t_f"]), nan=0.0)
    return TrainingData(x.to(device), scaler.condition(split["limits"]).to(device), split["index"])


class Trainer:
    """Holds the network, its EMA, the optimizer and the data; `run()` trains to config.steps."""

    def __init__(self, config: TrainConfig, resume: bool = False, overwrite: bool = False) -> None:
        """`resume`: continue the run in config.out; `overwrite`: replace the model or run there
        (at the first checkpoint). Without either, an out holding one is refused."""
        self.config = config
        self.out = Path(config.out)
        self._replace = check_output_dir(self.out, TRAIN_OUTPUTS, resume=resume, overwrite=overwrite,
                                         resumable=(self.out / TRAIN_JSON).is_file(), what="training run")
        train, val, self.store_identity = load_split(config.data, config.val_every_index)
        self.fingerprint = self.store_identity["fingerprint"]
        K = train["z"].shape[2]
        self.device = torch_device(config.device)
        state = self._read_state() if resume else None
        if state is not None and state["json"]["dataset_fingerprint"] != self.fingerprint:
            raise UserError(f"{self.out}: was trained on another dataset (fingerprint "
                            f"{state['json']['dataset_fingerprint'][:12]}...); use the same --data or another --out")
        self.steps_changes: list[dict[str, int]] = []
        if state is not None:
            self.steps_changes = check_resumed_config(self.out, state["json"], config)
        # a partial model (drag3dof store): its rows only, unconditional, the partner's scaler
        self.rows = image_rows(self.store_identity["rows"]) if "rows" in self.store_identity else None
        self.scaler = (_partial_model_scaler(config) if self.rows is not None or config.scaler_from
                       else TrajectoryScaler.fit(train["z"], train["t_f"], train["limits"]))
        self.train, self.val = _tensors(train, self.scaler, self.device), _tensors(val, self.scaler, self.device)
        self.net_cfg = (self.config.net_config(K, self.rows) if state is None
                        else NetConfig.from_dict(state["json"]["net"]))
        torch.manual_seed(config.seed)
        self.net = EnergyModel(self.net_cfg).to(self.device)
        self.ema = AveragedModel(self.net, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.schedule = cosine_schedule(1000)
        self.mask = torch.as_tensor(boundary_mask(K), device=self.device)
        self.loss_rows = torch.ones(self.mask.shape[0], 1, dtype=torch.bool, device=self.device)
        if self.rows is not None:
            self.loss_rows = torch.zeros_like(self.loss_rows)
            self.loss_rows[list(self.rows)] = True
        self.step = 0
        self.saved_step: int | None = None  # the step of the checkpoint on disk (None: none yet)
        self.history: list[dict[str, float]] = []
        if state is not None:
            self._restore(state)
        check_batch_memory(self._probe_step, config.batch, self.device)

    # --- one step -----------------------------------------------------------------------
    def _batch_generator(self, step: int) -> torch.Generator:
        return torch.Generator().manual_seed(self.config.seed * 1_000_003 + step)

    def loss_on(self, net: EnergyModel, x0: torch.Tensor, cond: torch.Tensor, g: torch.Generator,
                create_graph: bool) -> torch.Tensor:
        """Denoising loss |grad_x E(x_t) - noise|^2 over the entries that are not inpainted."""
        n = x0.shape[0]
        t = torch.randint(0, self.schedule.T, (n,), generator=g).to(self.device)
        noise = torch.randn(x0.shape, generator=g).to(self.device)
        conditioned = (torch.rand(n, generator=g) >= self.config.cond_dropout).to(self.device)
        if self.rows is not None:  # a partial model has no problem condition
            conditioned = torch.zeros_like(conditioned)
        sched = self.schedule
        ab = sched.alpha_bar.to(self.device)[t].view(-1, 1, 1)
        x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
        known = self.mask[None] & conditioned.view(-1, 1, 1)
        x_t = torch.where(known, x0, x_t)
        c = cond * conditioned.view(-1, 1).float()
        eps = net.eps(x_t, t, c, create_graph=create_graph)
        weight = ((~known) & self.loss_rows[None]).float()
        return ((eps - noise) ** 2 * weight).sum() / weight.sum()

    def _probe_step(self, n: int) -> None:
        """The loss and weight gradients of a training step on n examples (memory measurement:
        touches no weight, gradient buffer or random state of the run)."""
        idx = torch.zeros(n, dtype=torch.long, device=self.device)
        loss = self.loss_on(self.net, self.train.x[idx], self.train.cond[idx], torch.Generator().manual_seed(0),
                            create_graph=True)
        torch.autograd.grad(loss, [p for p in self.net.parameters() if p.requires_grad])

    def train_step(self) -> float:
        """One optimizer step; raises NonFiniteStep (and applies nothing) if the loss or the
        gradient is not finite."""
        cfg = self.config
        g = self._batch_generator(self.step)
        idx = torch.randint(0, len(self.train.x), (cfg.batch,), generator=g).to(self.device)
        self.net.train()
        loss = self.loss_on(self.net, self.train.x[idx], self.train.cond[idx], g, create_graph=True)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
        check_finite_step(self.step + 1, loss, norm)
        for group in self.opt.param_groups:
            group["lr"] = self.learning_rate(self.step)
        self.opt.step()
        self.ema.update_parameters(self.net)
        self.step += 1
        return float(loss.detach())

    def learning_rate(self, step: int) -> float:
        return cosine_lr(step, self.config.steps, self.config.lr, self.config.lr_min_fraction)

    def validation_loss(self) -> float:
        """EMA network on a fixed subset of held-out problems with fixed noise (comparable over time)."""
        g = torch.Generator().manual_seed(12345)
        n = min(self.config.val_size, len(self.val.x))
        net = self.ema.module.eval()
        losses = []
        for start in range(0, n, 256):
            sl = slice(start, min(start + 256, n))
            losses.append(float(self.loss_on(net, self.val.x[sl], self.val.cond[sl], g, create_graph=False))
                          * (sl.stop - sl.start))
        return sum(losses) / n

    # --- the loop -----------------------------------------------------------------------
    def run(self, progress: Callable[[int, int, float, float | None], None] | None = None,
            stop_after: int | None = None) -> dict[str, Any]:
        """Train to config.steps (or for `stop_after` more steps, then checkpoint and return)."""
        rate = run_steps(self, progress, stop_after)
        return {"step": self.step, "steps_per_s": rate, "val_loss": self.history[-1]["val_loss"] if self.history else None,
                "out": str(self.out)}

    # --- checkpoints --------------------------------------------------------------------
    def save(self) -> None:
        """Checkpoint: the EMA model, the training state and the loss curve. Weights that are not
        finite are not written (NonFiniteStep): the checkpoint on disk stays the last good one."""
        check_finite_weights(self.step, self.net, self.ema)
        self.out.mkdir(parents=True, exist_ok=True)
        replace_outputs(self._replace)
        self._replace = []
        meta = {"dataset": {"path": str(self.config.data), **self.store_identity,
                            "n_train": len(self.train.x), "n_val": len(self.val.x)},
                "train": {"step": self.step, "val_loss": self.history[-1]["val_loss"] if self.history else None,
                          "config": asdict(self.config), "steps_changes": self.steps_changes}}
        save_model(self.out, self.ema.module, self.scaler, meta)
        save_training_state(self.out, self.net, self.ema, self.opt, {
            "step": self.step, "dataset_fingerprint": self.fingerprint, "net": self.net_cfg.to_dict(),
            "config": asdict(self.config), "history": self.history, "steps_changes": self.steps_changes})
        plot_loss_curve(self.history, self.out / LOSS_PLOT)
        self.saved_step = self.step

    def _read_state(self) -> dict[str, Any] | None:
        return read_training_state(self.out)

    def _restore(self, state: dict[str, Any]) -> None:
        restore_training_state(state, self.net, self.ema, self.opt)
        self.step = self.saved_step = int(state["json"]["step"])
        self.history = list(state["json"]["history"])


# --- pieces shared with the distillation trainer (distill.py) ------------------------------

def check_run_settings(config: Any) -> None:
    """The optimizer settings a TrainConfig or DistillConfig must have, checked when it is made."""
    lr = config.lr
    if not (isinstance(lr, numbers.Real) and not isinstance(lr, bool) and math.isfinite(lr) and lr > 0):
        raise UserError(f"lr must be a finite number > 0, got {lr!r}")
    for name in ("steps", "batch"):
        value = getattr(config, name)
        if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 1):
            raise UserError(f"{name} must be an integer >= 1, got {value!r}")


def check_output_dir(out: Path, outputs: tuple[str, ...], *, resume: bool, overwrite: bool, resumable: bool,
                     what: str) -> list[Path]:
    """Refuse, before any work, an `out` a run could not write or whose files it would overwrite
    unasked, and a resume with nothing to resume. Returns the files of `outputs` already in
    `out` that an `overwrite` run replaces (at its first checkpoint, see replace_outputs)."""
    if resume and overwrite:
        raise UserError("resume and overwrite exclude each other: resume continues the run in "
                        f"{out}, overwrite replaces it")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a directory; the {what} writes a directory there: choose another --out")
    if not out.exists():
        parent = next((p for p in out.parents if p.exists()), Path("."))
        if not parent.is_dir():
            raise UserError(f"{out}: cannot be created: {parent} is a file, not a directory")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise UserError(f"{out}: cannot be created: {parent} is not writable")
    elif not os.access(out, os.W_OK | os.X_OK):
        raise UserError(f"{out}: is not writable")
    if resume:
        if not resumable:
            why = ("it does not exist" if not out.exists() else "it is empty" if not any(out.iterdir())
                   else f"no {TRAIN_JSON}")
            raise UserError(f"{out}: holds no {what} to resume ({why}); start one without --resume")
        return []
    existing = [out / name for name in outputs if (out / name).exists()]
    if existing and not overwrite:
        names = ", ".join(p.name for p in existing)
        if (out / TRAIN_JSON).exists():
            raise UserError(f"{out}: holds a {what} already ({names}); pass --resume to continue it, "
                            f"--overwrite to replace it, or choose another --out")
        raise UserError(f"{out}: holds files this {what} would overwrite ({names}); pass --overwrite to "
                        f"replace them, or choose another --out")
    return existing


def replace_outputs(paths: list[Path]) -> None:
    """Remove the files of the run an `overwrite` run replaces, just before its first checkpoint
    (so a run stopped before it leaves the old one whole, and never a mix of both)."""
    for path in paths:
        path.unlink(missing_ok=True)


def saved_settings(out: str | Path, names) -> dict[str, Any]:
    """The settings `names` of the run saved in `out` (its train_state.json), for a resume that
    leaves them out; empty where no readable run is saved (the resume itself then says why)."""
    try:
        stored = json.loads((Path(out) / TRAIN_JSON).read_text()).get("config")
    except (OSError, ValueError, AttributeError):
        return {}
    return {k: v for k, v in stored.items() if k in set(names)} if isinstance(stored, dict) else {}


def check_resumed_config(out: Path, state_doc: dict[str, Any], config: Any,
                         may_change: frozenset[str] = RESUME_MAY_CHANGE) -> list[dict[str, int]]:
    """Refuse to resume the run saved in `state_doc` with other settings than it was made with,
    except those in `may_change` (a setting missing from an older state counts as its default).
    Returns the run's record of `steps` changes, with this one appended if steps changed."""
    stored = state_doc.get("config") or {}
    changes = list(state_doc.get("steps_changes") or [])
    normal = lambda value: json.loads(json.dumps(value, default=str))  # noqa: E731  (tuples -> lists)
    differ = []
    for f in fields(config):
        if f.name in may_change:
            continue
        default = f.default if f.default is not MISSING else (
            f.default_factory() if f.default_factory is not MISSING else None)  # type: ignore[misc]
        was, now = normal(stored.get(f.name, default)), normal(getattr(config, f.name))
        if was != now:
            differ.append(f"{f.name} {was!r} (now {now!r})")
    if differ:
        raise UserError(f"{out}: the run there was made with other settings: {', '.join(differ)}; resume with "
                        f"the settings it was started with (only steps may change), or start a new run "
                        f"(--overwrite, or another --out)")
    step, was_steps = int(state_doc.get("step", 0)), stored.get("steps", config.steps)
    if config.steps < step:
        raise UserError(f"{out}: the run there is at step {step}, beyond steps {config.steps}; "
                        f"resume with steps >= {step}")
    if was_steps != config.steps:
        changes.append({"step": step, "steps": config.steps, "was": was_steps})
    return changes


# --- memory ---------------------------------------------------------------------------------

def activation_bytes_per_example(step: Callable[[int], Any]) -> int:
    """Bytes autograd keeps per example in one training step: every tensor saved for a backward
    pass (double backprop included), summed over a step on 2 examples less one on 1 (so the
    weights, saved alike in both, cancel). `step(n)` runs a training step's loss and gradients."""
    def saved(n: int) -> int:
        total = 0

        def pack(t: torch.Tensor) -> torch.Tensor:
            nonlocal total
            total += t.numel() * t.element_size()
            return t
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            step(n)
        return total
    return max(saved(2) - saved(1), 1)


def memory_limit_bytes(device: torch.device) -> int:
    """BATCH_MEMORY_FRACTION of the device's memory: the GPU's, or the machine's RAM (or its
    cgroup limit, where lower)."""
    if device.type == "cuda":
        total = torch.cuda.get_device_properties(device).total_memory
    else:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
            try:
                total = min(total, int(Path(path).read_text().strip()))
            except (OSError, ValueError):
                pass
    return int(total * BATCH_MEMORY_FRACTION)


def _size(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def check_batch_memory(step: Callable[[int], Any], batch: int, device: torch.device) -> None:
    """Refuse a batch whose training step would need more memory than memory_limit_bytes."""
    per = activation_bytes_per_example(step)
    limit = memory_limit_bytes(device)
    where = "this machine's memory" if device.type == "cpu" else f"the memory of {device.type}:{device.index or 0}"
    if per * batch > limit:
        raise UserError(f"batch {batch} needs about {_size(per * batch)} for one training step "
                        f"({_size(per)} per example for this network), over the limit of {_size(limit)} "
                        f"({BATCH_MEMORY_FRACTION:.0%} of {where}); the largest batch within it is {limit // per}")


# --- divergence -----------------------------------------------------------------------------

class NonFiniteStep(Exception):
    """Training step `step` (1-based) has a loss, gradient or weights that are not finite; run()
    turns it into a UserError (diverged)."""

    def __init__(self, step: int, what: str) -> None:
        super().__init__(what)
        self.step = step


def check_finite_step(step: int, loss: torch.Tensor, grad_norm: torch.Tensor) -> None:
    """Before the optimizer applies step `step` (1-based): its loss and gradient norm must be finite."""
    loss = loss.detach()
    if not bool(torch.isfinite(loss) & torch.isfinite(grad_norm)):  # one device sync
        if not torch.isfinite(loss):
            raise NonFiniteStep(step, f"the loss is {float(loss)}")
        raise NonFiniteStep(step, f"the gradient norm is {float(grad_norm)}")


def check_finite_weights(step: int, *nets: torch.nn.Module) -> None:
    """Before the checkpoint after step `step` is written: every weight (and EMA weight) must be finite."""
    for net in nets:
        if not all(bool(torch.isfinite(p).all()) for p in net.parameters()):
            raise NonFiniteStep(step, "the weights are not finite")


def diverged(out: Path, exc: NonFiniteStep, config: Any, saved_step: int | None) -> UserError:
    """The one-line error of a run stopped by NonFiniteStep."""
    kept = (f"the checkpoint of step {saved_step} in {out} is kept" if saved_step is not None
            else f"nothing was saved in {out}")
    return UserError(f"training diverged at step {exc.step}: {exc} (lr {config.lr:g}, batch {config.batch}); "
                     f"{kept}; train again with a lower lr")


def cosine_lr(step: int, total: int, lr: float, min_fraction: float) -> float:
    """Linear warm-up (500 steps, or a tenth of a short run), then cosine decay to lr * min_fraction."""
    warmup = min(500, total // 10 + 1)
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return lr * (min_fraction + (1 - min_fraction) * 0.5 * (1 + math.cos(math.pi * progress)))


def save_training_state(out: Path, net: torch.nn.Module, ema: AveragedModel, opt: torch.optim.Optimizer,
                        doc: dict[str, Any]) -> None:
    """Raw weights, EMA and Adam moments (safetensors) plus `doc` and the optimizer's param
    groups (JSON), each written atomically: what an exact resume needs."""
    from safetensors.torch import save_file

    tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    tensors.update({f"ema.{k}": v.detach().cpu().contiguous() for k, v in ema.state_dict().items()})
    opt_state = opt.state_dict()
    for i, s in opt_state["state"].items():
        for name, value in s.items():
            tensors[f"adam.{i}.{name}"] = torch.as_tensor(value).detach().cpu().contiguous()
    tmp = out / (TRAIN_WEIGHTS + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(out / TRAIN_WEIGHTS)
    write_json_atomic(out / TRAIN_JSON, {"format": "trajdiffuser.train_state", "code_version": __version__, **doc,
                                         "param_groups": opt_state["param_groups"]})


def read_training_state(out: Path) -> dict[str, Any] | None:
    """{"json": doc, "tensors": ...} of a run in `out`, or None if it holds none."""
    from .checkpoint import read_weights

    path = out / TRAIN_JSON
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: corrupt training state ({exc})") from None
    if doc.get("format") != "trajdiffuser.train_state":
        raise ModelError(f"{path}: not a trajdiffuser training state")
    return {"json": doc, "tensors": read_weights(out / TRAIN_WEIGHTS)}


def restore_training_state(state: dict[str, Any], net: torch.nn.Module, ema: AveragedModel,
                           opt: torch.optim.Optimizer) -> None:
    tensors = state["tensors"]
    pick = lambda prefix: {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}  # noqa: E731
    net.load_state_dict(pick("net."))
    ema.load_state_dict(pick("ema."))
    adam: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in pick("adam.").items():
        i, name = key.split(".", 1)
        adam.setdefault(int(i), {})[name] = value
    opt.load_state_dict({"state": adam, "param_groups": state["json"]["param_groups"]})


def plot_loss_curve(history: list[dict[str, float]], path: Path, ylabel: str = "denoising loss") -> None:
    from matplotlib.figure import Figure

    if not history:
        return
    fig = Figure(figsize=(7, 4), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    steps = [h["step"] for h in history]
    ax.plot(steps, [h["train_loss"] for h in history], label="train (mean since last point)")
    ax.plot(steps, [h["val_loss"] for h in history], label="validation (EMA, held-out problems)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, format="png")
    tmp.replace(path)


def run_steps(run, progress: Callable[[int, int, float, float | None], None] | None = None,
              stop_after: int | None = None) -> float:
    """The loop of training and of distillation: `run` (a Trainer or a Distiller) steps to
    config.steps (or `stop_after` more steps), records the validation loss every eval_every
    steps and checkpoints every checkpoint_every steps and where it stops (a run with nothing
    left to train still writes its checkpoint with this code). Ctrl-C (or SIGTERM)
    checkpoints and raises TrainInterrupted; a non-finite step raises the divergence error.
    Returns the steps per second."""
    cfg = run.config
    window: list[float] = []
    t0, step0 = time.perf_counter(), run.step
    stop = cfg.steps if stop_after is None else min(cfg.steps, run.step + stop_after)
    try:
        try:
            with stop_signals_as_interrupt():
                while run.step < stop:
                    window.append(run.train_step())
                    if run.step % cfg.eval_every == 0 or run.step == cfg.steps:
                        val = run.validation_loss()
                        run.history.append({"step": run.step, "train_loss": float(np.mean(window)), "val_loss": val,
                                            "wall_s": time.perf_counter() - t0})
                        window.clear()
                    if run.step % cfg.checkpoint_every == 0 or run.step == stop:
                        run.save()
                    if progress:
                        progress(run.step, cfg.steps, window[-1] if window else run.history[-1]["train_loss"],
                                 run.history[-1]["val_loss"] if run.history else None)
                if run.step == step0:
                    run.save()
        except KeyboardInterrupt:
            run.save()
            raise TrainInterrupted(run.step) from None
    except NonFiniteStep as exc:
        raise diverged(run.out, exc, cfg, run.saved_step) from None
    return (run.step - step0) / max(time.perf_counter() - t0, 1e-9)


def torch_device(name: str) -> torch.device:
    """The torch device of `--device` (cpu | cuda), refused with one line where it is not there."""
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available (allowed here: cpu)")
    if name not in ("cpu", "cuda"):
        raise UserError(f"--device '{name}' is not known (allowed: cpu, cuda)")
    return torch.device(name)
