"""The training loop that training (train.py) and distillation (distill.py) share.

A run is a network trained with AdamW under a cosine learning rate, an EMA of its weights,
a validation loss every `eval_every` steps, a checkpoint every `checkpoint_every` steps and
where it stops, and an exact resume. `TrainingRun` holds all of that; a model supplies what is
its own: the network, the loss of a batch, the validation loss, a probe step for the memory
check and what a checkpoint writes besides the training state (`save_files`).

Every step draws its batch (and whatever else the loss draws) from a generator seeded by
(seed, step), so a run resumed from a checkpoint continues exactly as if it had never stopped:
same batches, same weights (tests/test_diffusion.py and tests/test_distill.py check it bit for
bit).

Guards, each a one-line UserError before or instead of a bad result:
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

OUT/train_state.json, train_state.safetensors   raw weights, EMA, Adam moments, step, settings,
                                                 history: what an exact resume needs
OUT/loss.png                                    the loss curve
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import KW_ONLY, MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from .. import __version__
from ..checks import is_finite, is_int
from ..errors import UserError
from ..signals import stop_signals_as_interrupt
from .checkpoint import ModelError, read_weights, write_json_atomic

TRAIN_JSON, TRAIN_WEIGHTS = "train_state.json", "train_state.safetensors"
LOSS_PLOT = "loss.png"
# the settings a resumed run may change: where things are (the data are checked by content),
# the device, bookkeeping, and `steps` (a run may be extended; recorded in steps_changes)
RESUME_MAY_CHANGE = frozenset({"data", "out", "device", "eval_every", "checkpoint_every", "steps"})
# a batch whose measured activation memory exceeds this share of the device's memory is refused
# (the measure counts every tensor autograd keeps, views included: the peak resident memory of a
# training step was 0.7-0.8 of it for both backbones on the CPU)
BATCH_MEMORY_FRACTION = 0.75
GRAD_CLIP = 1.0  # the gradient's norm is clipped to this before every step


@dataclass(frozen=True)
class RunConfig:
    """The settings of the optimizer run, shared by TrainConfig and DistillConfig (which add
    their model's own, and may change a default). Keyword-only, but `data`."""

    data: str  # the training store
    _: KW_ONLY
    steps: int = 20000
    batch: int = 50
    lr: float = 1e-3
    lr_min_fraction: float = 0.05  # cosine decay of the learning rate down to lr * this
    weight_decay: float = 0.0  # AdamW's
    ema_decay: float = 0.999
    val_every_index: int = 20  # problems whose index is a multiple of this are the validation set
    val_size: int = 512  # validation examples
    eval_every: int = 250  # steps between validation losses
    checkpoint_every: int = 500
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        check_run_settings(self)


class TrainInterrupted(Exception):
    def __init__(self, step: int) -> None:
        super().__init__(f"interrupted at step {step}")
        self.step = step


class TrainingRun:
    """A network, its EMA and optimizer, the step and the loss history of one run in `out`.

    A subclass (train.Trainer, distill.Distiller) calls, in its __init__, `_open_output` (first:
    the output guards), `read_state` and `_resumed_settings` on a resume, `_build` for the
    network and `_check_memory` (last), and defines:
      OUTPUTS, WHAT, LOSS_LABEL                 what save() writes, the run's name, the plot's label
      n_train                                    the number of training examples
      batch_loss(idx, g)                         the training loss of the examples idx (g: the step's
                                                 generator, already used for idx)
      validation_loss()                          on the held-out examples, with the EMA network
      _probe_step(n)                             a step's loss and weight gradients on n made-up
                                                 examples (touching no state of the run)
      save_files(train_meta) -> state_meta       the model's files; what train_state.json adds
    """

    OUTPUTS: tuple[str, ...] = ()
    WHAT = "training run"
    LOSS_LABEL = "loss"
    config: RunConfig

    # --- set-up (called by the subclass's __init__) --------------------------------------
    def _open_output(self, config: RunConfig, out: Path, *, resume: bool, overwrite: bool, resumable: bool,
                     inputs: tuple[str, ...] = ()) -> None:
        """`inputs`: the stores the run reads, which `out` must not be or lie in."""
        self.config = config
        self.out = out
        check_apart(out, inputs)
        self._replace = check_output_dir(out, self.OUTPUTS, resume=resume, overwrite=overwrite,
                                         resumable=resumable, what=self.WHAT)
        self.steps_changes: list[dict[str, int]] = []

    def _resumed_settings(self, state: dict[str, Any], may_change: frozenset[str] = RESUME_MAY_CHANGE) -> None:
        self.steps_changes = check_resumed_config(self.out, state["json"], self.config, may_change)

    def _build(self, make_net: Callable[[], nn.Module], state: dict[str, Any] | None) -> None:
        """The network (made after seeding torch with the run's seed), its EMA and AdamW; the
        saved weights, moments, step and history where `state` is a run to resume."""
        cfg = self.config
        torch.manual_seed(cfg.seed)
        self.net = make_net()
        self.ema = AveragedModel(self.net, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step = 0
        self.saved_step: int | None = None  # the step of the checkpoint on disk (None: none yet)
        self.history: list[dict[str, float]] = []
        if state is not None:
            restore_training_state(state, self.net, self.ema, self.opt)
            self.step = self.saved_step = int(state["json"]["step"])
            self.history = list(state["json"]["history"])

    def _check_memory(self) -> None:
        check_batch_memory(self._probe_step, self.config.batch, self.device)

    # --- the model's parts ---------------------------------------------------------------
    @property
    def n_train(self) -> int:
        raise NotImplementedError

    def batch_loss(self, idx: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def validation_loss(self) -> float:
        raise NotImplementedError

    def _probe_step(self, n: int) -> None:
        raise NotImplementedError

    def save_files(self, train_meta: dict[str, Any]) -> dict[str, Any]:
        raise NotImplementedError

    def summary(self) -> dict[str, Any]:
        """What run() reports beyond step, steps_per_s, val_loss and out."""
        return {}

    # --- one step ------------------------------------------------------------------------
    def batch_generator(self, step: int) -> torch.Generator:
        return torch.Generator().manual_seed(self.config.seed * 1_000_003 + step)

    def learning_rate(self, step: int) -> float:
        return cosine_lr(step, self.config.steps, self.config.lr, self.config.lr_min_fraction)

    def train_step(self) -> float:
        """One optimizer step; raises NonFiniteStep (and applies nothing) if the loss or the
        gradient is not finite."""
        g = self.batch_generator(self.step)
        idx = torch.randint(0, self.n_train, (self.config.batch,), generator=g).to(self.device)
        self.net.train()
        loss = self.batch_loss(idx, g)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), GRAD_CLIP)
        check_finite_step(self.step + 1, loss, norm)
        for group in self.opt.param_groups:
            group["lr"] = self.learning_rate(self.step)
        self.opt.step()
        self.ema.update_parameters(self.net)
        self.step += 1
        return float(loss.detach())

    # --- the loop ------------------------------------------------------------------------
    def run(self, progress: Callable[[int, int, float, float | None], None] | None = None,
            stop_after: int | None = None) -> dict[str, Any]:
        """Train to config.steps (or for `stop_after` more steps), recording the validation loss
        every eval_every steps and checkpointing every checkpoint_every steps and where it stops
        (a run with nothing left to train still writes its checkpoint with this code). Ctrl-C (or
        SIGTERM) checkpoints and raises TrainInterrupted; a non-finite step raises the divergence
        error."""
        cfg = self.config
        window: list[float] = []
        t0, step0 = time.perf_counter(), self.step
        stop = cfg.steps if stop_after is None else min(cfg.steps, self.step + stop_after)
        try:
            try:
                with stop_signals_as_interrupt():
                    while self.step < stop:
                        window.append(self.train_step())
                        if self.step % cfg.eval_every == 0 or self.step == cfg.steps:
                            val = self.validation_loss()
                            self.history.append({"step": self.step, "train_loss": float(np.mean(window)),
                                                 "val_loss": val, "wall_s": time.perf_counter() - t0})
                            window.clear()
                        if self.step % cfg.checkpoint_every == 0 or self.step == stop:
                            self.save()
                        if progress:
                            progress(self.step, cfg.steps, window[-1] if window else self.history[-1]["train_loss"],
                                     self.history[-1]["val_loss"] if self.history else None)
                    if self.step == step0:
                        self.save()
            except KeyboardInterrupt:
                self.save()
                raise TrainInterrupted(self.step) from None
        except NonFiniteStep as exc:
            raise diverged(self.out, exc, cfg, self.saved_step) from None
        rate = (self.step - step0) / max(time.perf_counter() - t0, 1e-9)
        return {"step": self.step, "steps_per_s": rate, "val_loss": self.last_val_loss(), **self.summary(),
                "out": str(self.out)}

    def last_val_loss(self) -> float | None:
        return self.history[-1]["val_loss"] if self.history else None

    # --- checkpoints ---------------------------------------------------------------------
    def save(self) -> None:
        """Checkpoint: the model's files (EMA weights), the training state and the loss curve.
        Weights that are not finite are not written (NonFiniteStep): the checkpoint on disk
        stays the last good one."""
        check_finite_weights(self.step, self.net, self.ema)
        self.out.mkdir(parents=True, exist_ok=True)
        replace_outputs(self._replace)
        self._replace = []
        config = asdict(self.config)
        state_meta = self.save_files({"step": self.step, "val_loss": self.last_val_loss(), "config": config,
                                      "steps_changes": self.steps_changes})
        save_training_state(self.out, self.net, self.ema, self.opt, {
            "step": self.step, **state_meta, "config": config, "history": self.history,
            "steps_changes": self.steps_changes})
        plot_loss_curve(self.history, self.out / LOSS_PLOT, ylabel=self.LOSS_LABEL)
        self.saved_step = self.step


def mean_over_chunks(n: int, size: int, loss_of: Callable[[slice], torch.Tensor]) -> float:
    """The mean of a per-example-mean loss over examples 0..n, in chunks of `size`."""
    total = 0.0
    for start in range(0, n, size):
        sl = slice(start, min(start + size, n))
        total += float(loss_of(sl)) * (sl.stop - sl.start)
    return total / n


# --- guards ---------------------------------------------------------------------------------

def check_run_settings(config: Any) -> None:
    """The optimizer settings a run's config must have, checked when it is made."""
    lr = config.lr
    if not is_finite(lr, 0, above=True):
        raise UserError(f"lr must be a finite number > 0, got {lr!r}")
    for name in ("steps", "batch"):
        value = getattr(config, name)
        if not is_int(value, 1):
            raise UserError(f"{name} must be an integer >= 1, got {value!r}")


def check_apart(out: Path, inputs: tuple[str, ...]) -> None:
    """Refuse an `out` that is one of the run's input stores or lies inside one: the run would
    write its model files among the store's."""
    where = out.resolve()
    for data in inputs:
        store = Path(data).resolve()
        if where == store or store in where.parents:
            raise UserError(f"{out}: is inside the dataset {data} the run reads; choose an --out outside it")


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


def torch_device(name: str) -> torch.device:
    """The torch device of `--device` (cpu | cuda), refused with one line where it is not there."""
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available (allowed here: cpu)")
    if name not in ("cpu", "cuda"):
        raise UserError(f"--device '{name}' is not known (allowed: cpu, cuda)")
    return torch.device(name)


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


# --- the training state ---------------------------------------------------------------------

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


def plot_loss_curve(history: list[dict[str, float]], path: Path, ylabel: str = "loss") -> None:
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
