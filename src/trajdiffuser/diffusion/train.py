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
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from .. import __version__
from ..signals import stop_signals_as_interrupt
from ..errors import UserError
from ..layout import GROUPS
from .checkpoint import ModelError, save_model, write_json_atomic
from .networks import ARCH_DEFAULTS, EnergyModel, NetConfig
from .representation import LIMIT_FIELDS, TrajectoryScaler, boundary_mask
from .schedule import cosine_schedule

TRAIN_JSON, TRAIN_WEIGHTS = "train_state.json", "train_state.safetensors"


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

    def net_config(self, K: int, rows: tuple[int, ...] | None = None) -> NetConfig:
        if self.arch not in ARCH_DEFAULTS:
            raise UserError(f"--arch '{self.arch}' is not known (allowed: {', '.join(ARCH_DEFAULTS)})")
        base = ARCH_DEFAULTS[self.arch].to_dict()
        return NetConfig.from_dict({**base, **self.net, "K": K, "rows": rows})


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

    def __init__(self, config: TrainConfig, resume: bool = False) -> None:
        self.config = config
        self.out = Path(config.out)
        train, val, self.store_identity = load_split(config.data, config.val_every_index)
        self.fingerprint = self.store_identity["fingerprint"]
        K = train["z"].shape[2]
        self.device = _device(config.device)
        state = self._read_state() if resume else None
        if state is not None and state["json"]["dataset_fingerprint"] != self.fingerprint:
            raise UserError(f"{self.out}: was trained on another dataset (fingerprint "
                            f"{state['json']['dataset_fingerprint'][:12]}...); use the same --data or another --out")
        if state is None and (self.out / TRAIN_JSON).exists():
            raise UserError(f"{self.out}: holds a training run already; pass --resume to continue it, "
                            f"or choose another --out")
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
        self.history: list[dict[str, float]] = []
        if state is not None:
            self._restore(state)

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

    def train_step(self) -> float:
        cfg = self.config
        g = self._batch_generator(self.step)
        idx = torch.randint(0, len(self.train.x), (cfg.batch,), generator=g).to(self.device)
        self.net.train()
        loss = self.loss_on(self.net, self.train.x[idx], self.train.cond[idx], g, create_graph=True)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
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
        cfg = self.config
        window: list[float] = []
        t0, step0 = time.perf_counter(), self.step
        stop = cfg.steps if stop_after is None else min(cfg.steps, self.step + stop_after)
        try:
            with stop_signals_as_interrupt():
                self._loop(stop, window, progress)
                if self.step == step0:  # nothing to train: still write the checkpoint with this code
                    self.save()
        except KeyboardInterrupt:
            self.save()
            raise TrainInterrupted(self.step) from None
        rate = (self.step - step0) / max(time.perf_counter() - t0, 1e-9)
        return {"step": self.step, "steps_per_s": rate, "val_loss": self.history[-1]["val_loss"] if self.history else None,
                "out": str(self.out)}

    def _loop(self, stop: int, window: list[float], progress) -> None:
        cfg = self.config
        t0 = time.perf_counter()
        while self.step < stop:
            window.append(self.train_step())
            if self.step % cfg.eval_every == 0 or self.step == cfg.steps:
                val = self.validation_loss()
                self.history.append({"step": self.step, "train_loss": float(np.mean(window)), "val_loss": val,
                                     "wall_s": time.perf_counter() - t0})
                window.clear()
            if self.step % cfg.checkpoint_every == 0 or self.step == stop:
                self.save()
            if progress:
                progress(self.step, cfg.steps, window[-1] if window else self.history[-1]["train_loss"],
                         self.history[-1]["val_loss"] if self.history else None)

    # --- checkpoints --------------------------------------------------------------------
    def save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        meta = {"dataset": {"path": str(self.config.data), **self.store_identity,
                            "n_train": len(self.train.x), "n_val": len(self.val.x)},
                "train": {"step": self.step, "val_loss": self.history[-1]["val_loss"] if self.history else None,
                          "config": asdict(self.config)}}
        save_model(self.out, self.ema.module, self.scaler, meta)
        save_training_state(self.out, self.net, self.ema, self.opt, {
            "step": self.step, "dataset_fingerprint": self.fingerprint, "net": self.net_cfg.to_dict(),
            "config": asdict(self.config), "history": self.history})
        plot_loss_curve(self.history, self.out / "loss.png")

    def _read_state(self) -> dict[str, Any] | None:
        return read_training_state(self.out)

    def _restore(self, state: dict[str, Any]) -> None:
        restore_training_state(state, self.net, self.ema, self.opt)
        self.step = int(state["json"]["step"])
        self.history = list(state["json"]["history"])


# --- pieces shared with the distillation trainer (distill.py) ------------------------------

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


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available (allowed here: cpu)")
    if name not in ("cpu", "cuda"):
        raise UserError(f"--device '{name}' is not known (allowed: cpu, cuda)")
    return torch.device(name)
