"""Training of the energy model: the denoising loss through the energy gradient, in the training
loop of loop.py (AdamW, cosine learning rate, EMA, validation, checkpoints, exact resume, and
its guards: output directory, resumed settings, batch memory, divergence).

Every step draws its batch, diffusion steps, noise and condition dropout from the step's
generator (seeded by (seed, step)), so a resumed run continues exactly as if it had never
stopped (tests/test_diffusion.py checks it bit for bit).

Conditioning during training mirrors sampling: for a conditioned example the boundary
entries of x_t are replaced by their clean values (inpainting) and the loss is taken over
the other entries only; with probability `cond_dropout` an example is unconditional (no
inpainting, condition zeroed) so the same network also samples as the paper's unconditional
model, and classifier-free guidance has both terms; with probability `state_dropout` a
conditioned example of a network that takes the initial state sees the limits only (no
inpainting), as a vehicle-only draw does.

Split: problems whose index is a multiple of `val_every_index` (default 20, i.e. 5 %) are the
validation set; the scaler is fitted on the training split only.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..checks import is_finite, is_int
from ..errors import UserError
from ..layout import GROUPS, N_STATE
from ..models import MODEL_JSON, MODEL_WEIGHTS
from ..sampling_plan import CHAIN_STEPS, DDIM_STEPS
from ..threads import limited
from .checkpoint import load_model, save_model
from .loop import (LOSS_PLOT, TRAIN_JSON, TRAIN_WEIGHTS, RunConfig, TrainingRun, mean_over_chunks,
                   read_training_state, torch_device)
from .networks import ARCH_DEFAULTS, EnergyModel, NetConfig
from .representation import LIMIT_FIELDS, N_COND, TF_ROW, TrajectoryScaler, boundary_mask, rate_map_of
from .schedule import cosine_schedule

HEAD_FIT_STEPS = 8000  # Adam steps of a new t_f head's regression (Trainer._fit_t_f_head; ~2 min here)

TRAIN_OUTPUTS = (MODEL_JSON, MODEL_WEIGHTS, TRAIN_JSON, TRAIN_WEIGHTS, LOSS_PLOT)  # what save() writes


@dataclass(frozen=True)
class TrainConfig(RunConfig):
    """The optimizer run's settings are RunConfig's; these are the energy model's."""

    out: str
    arch: str = "unet1d"
    cond_dropout: float = 0.1
    # of the conditioned examples of a network that takes the initial state (NetConfig.cond_state),
    # this fraction sees the vehicle's limits only: no initial state, nothing inpainted, as
    # TrajDiffuser.sample(boundary=False) draws them
    state_dropout: float = 0.1
    net: dict = field(default_factory=dict)  # overrides of the architecture's NetConfig
    # A model of part of the trajectory (a drag3dof store) shares the scaled space of the model
    # it will be composed with, so it takes that model's scaler: MODEL_DIR, None = the shipped one.
    # A full model fits its own scaler unless this names one (a retrained model that keeps the
    # scaled space of the partial models already trained for it).
    scaler_from: str | None = None
    # Physics on the denoised estimate (issue "generative model"): weight of the dynamics defect
    # of x0(x_t) = (x_t - sqrt(1 - ab) eps) / sqrt(ab) at the example's t_f, each example
    # weighted by ab (its estimate is sharp only at low noise), in units of the straight line's
    # defect (distill's DefectLoss). 0: the plain denoising loss. `init_from`: start from that model's weights
    # and scaler (a fine-tune in the same scaled space).
    physics: float = 0.0
    # the physics term only on examples drawn below this diffusion step (None: at every step).
    # A sampler's last x_0 estimates are taken at low steps (the default DDIM: 32 and 0), where the estimate
    # is close to one trajectory; at high noise it is a blur of many, not a trajectory itself.
    physics_t_max: int | None = None
    # weight of the first interval (the inpainted initial state to node 1) in that term: the
    # interval the network's output must join to a state it did not draw
    physics_first_interval: float = 1.0
    # Physics on the sampler's own output: weight of the dynamics defect of the sample that the
    # default DDIM's last physics_chain_steps steps make, unguided, from a noised training example
    # (differentiated through every step), on up to CHAIN_FRACTION of the batch: its first
    # inpainted examples. The x0 term above
    # sees estimates of forward-noised data; the sampler's last steps start from its own
    # earlier steps, which is what a draw keeps.
    physics_chain: float = 0.0
    # the guidance of those steps: 0 unguided (one network pass a step); the draws' default
    # (sampling_plan.GUIDANCE) makes the term see what a draw keeps, at two passes a step
    physics_chain_guidance: float = 0.0
    # how many of the default DDIM's last steps the chain term runs (default CHAIN_STEPS)
    physics_chain_steps: int = CHAIN_STEPS
    init_from: str | None = None
    # the omega rows of nodes 1..K-1 as residuals to the integral of the torque
    # (representation.py): a new scaled space for those rows, the others kept (init_from's too)
    omega_from_torque: bool = False
    # the states after node 0 as the simulation of the thrust (representation.py): a new scaled
    # space for them, every other entry kept (init_from's too)
    states_from_thrust: bool = False
    # the physics terms at the estimate's own t_f instead of the example's: where the states are
    # simulated, t_f is part of what lands the simulation (with drawn states it let an
    # inconsistent estimate move t_f instead: docs/journal.md)
    physics_estimate_t_f: bool = False
    # with it: the physics terms move the thrust only, not the estimate's t_f (its gradient is
    # stopped there), so that t_f is learned from the denoising loss alone
    physics_t_f_detached: bool = False
    # weight of the t_f row in the denoising loss of a training step (validation stays at 1)
    t_f_weight: float = 1.0
    # t_f held below this diffusion step (NetConfig.t_f_held_below, samplers.HeldRow): examples
    # drawn below it see their t_f clean, a known entry, as the samplers hold it there. None:
    # the initial model's (a new one: 0, never held)
    t_f_held_below: int | None = None
    # t_f's energy from a regression head on the condition (networks.TFHead); one the initial
    # model lacks starts from a fit of the examples' t_f (Trainer._fit_t_f_head). None: the
    # initial model's (a new one: none)
    t_f_head: bool | None = None
    head_fit_steps: int = HEAD_FIT_STEPS  # that fit's Adam steps

    def __post_init__(self) -> None:
        super().__post_init__()
        if not is_int(self.head_fit_steps, 0):
            raise UserError(f"head_fit_steps must be an integer >= 0, got {str(self.head_fit_steps)[:40]}")
        # unconditional examples > 0: classifier-free guidance (on by default) and unconditional
        # draws read the network's null condition, which only they train
        if not (is_finite(self.cond_dropout, 0) and 0 < self.cond_dropout < 1):
            raise UserError(f"cond_dropout must be a fraction in (0, 1) (guidance and unconditional draws "
                            f"need unconditional examples), got {str(self.cond_dropout)[:40]}")
        if not (is_finite(self.state_dropout, 0) and self.state_dropout < 1):
            raise UserError(f"state_dropout must be a fraction in [0, 1), got {str(self.state_dropout)[:40]}")
        if not is_finite(self.t_f_weight, 0):
            raise UserError(f"t_f_weight must be a finite number >= 0, got {str(self.t_f_weight)[:40]}")
        if self.t_f_held_below is not None and not is_int(self.t_f_held_below, 0, 1000):
            raise UserError(f"t_f_held_below must be an integer in [0, 1000], got {str(self.t_f_held_below)[:40]}")
        w, t_max = self.physics, self.physics_t_max
        if not is_finite(w, 0):
            raise UserError(f"physics must be a finite number >= 0, got {str(w)[:40]}")
        if t_max is not None and not is_int(t_max, 1):
            raise UserError(f"physics_t_max must be an integer >= 1 or None, got {str(t_max)[:40]}")
        w0 = self.physics_first_interval
        if not is_finite(w0, 0):
            raise UserError(f"physics_first_interval must be a finite number >= 0, got {str(w0)[:40]}")
        if not is_finite(self.physics_chain, 0):
            raise UserError(f"physics_chain must be a finite number >= 0, got {str(self.physics_chain)[:40]}")
        if not is_int(self.physics_chain_steps, 1, DDIM_STEPS):
            raise UserError(f"physics_chain_steps must be an integer in [1, {DDIM_STEPS}], "
                            f"got {str(self.physics_chain_steps)[:40]}")
        if not is_finite(self.physics_chain_guidance, 0):
            raise UserError("physics_chain_guidance must be a finite number >= 0, "
                            f"got {str(self.physics_chain_guidance)[:40]}")

    def net_config(self, K: int, rows: tuple[int, ...] | None = None) -> NetConfig:
        if self.arch not in ARCH_DEFAULTS:
            raise UserError(f"--arch '{self.arch}' is not known (allowed: {', '.join(ARCH_DEFAULTS)})")
        base = ARCH_DEFAULTS[self.arch].to_dict()
        try:
            # a partial model has no problem condition (train.loss_on), so no initial state in it
            cfg = NetConfig.from_dict({**base, **self.net, "K": K, "rows": rows,
                                       **({"cond_state": False} if rows is not None else {})})
            EnergyModel(cfg)  # sizes bounded by NetConfig.check_sizes; built here to fail before the run
        except (ValueError, TypeError) as exc:
            raise UserError(f"network: {str(exc)[:160]}") from None
        return cfg


CHAIN_FRACTION = 0.25  # of a batch's examples (the term costs physics_chain_steps network passes each)

# what a resumed run takes from the saved run where it is not told otherwise (loop.saved_settings)
RESUME_TAKES = tuple(f.name for f in fields(TrainConfig) if f.name not in ("data", "out", "device"))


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


def _scaler_from(config: TrainConfig, partial: bool) -> TrajectoryScaler:
    """--scaler-from's scaled space (a partial model's default: the shipped model's). A partial
    model reads r, v and T as they are, so where the shipped model's image holds no states
    (simulated from the thrust, representation.py; the default's) it takes the space of the
    shipped model that holds them (models/drawn, the shipped drag model's too), and
    compose/drag.py reads it through physical units."""
    from ..models import SHIPPED_DRAWN_MODEL

    scaler = load_model(config.scaler_from).scaler
    if not (partial and scaler.vehicle is not None):
        return scaler
    if config.scaler_from is not None:
        raise UserError(f"--scaler-from {config.scaler_from}: its image holds no states (they are simulated from "
                        "the thrust); a partial model needs one that holds them, e.g. src/trajdiffuser/models/drawn")
    return load_model(SHIPPED_DRAWN_MODEL).scaler


def _tensors(split: dict, scaler: TrajectoryScaler, device: str, cond_state: bool) -> TrainingData:
    # rows a partial model does not define are NaN in its store; they are never read (the
    # network sees cfg.rows only) and are set to the scaled center so no NaN enters a tensor
    x = torch.nan_to_num(scaler.encode(split["z"], split["t_f"]), nan=0.0)
    states = split["z"][:, :N_STATE, 0] if cond_state else None
    cond = scaler.condition(split["limits"], initial_states=states)
    return TrainingData(x.to(device), cond.to(device), split["index"])


class Trainer(TrainingRun):
    """The energy network and its data in the training loop; `run()` trains to config.steps."""

    OUTPUTS = TRAIN_OUTPUTS
    WHAT = "training run"
    LOSS_LABEL = "denoising loss"

    def __init__(self, config: TrainConfig, resume: bool = False, overwrite: bool = False) -> None:
        """`resume`: continue the run in config.out; `overwrite`: replace the model or run there
        (at the first checkpoint). Without either, an out holding one is refused."""
        out = Path(config.out)
        self._open_output(config, out, resume=resume, overwrite=overwrite, resumable=(out / TRAIN_JSON).is_file(),
                          inputs=(config.data,))
        train, val, self.store_identity = load_split(config.data, config.val_every_index)
        self.fingerprint = self.store_identity["fingerprint"]
        K = train["z"].shape[2]
        self.device = torch_device(config.device)
        state = read_training_state(out) if resume else None
        if state is not None:
            if state["json"]["dataset_fingerprint"] != self.fingerprint:
                raise UserError(f"{out}: was trained on another dataset (fingerprint "
                                f"{state['json']['dataset_fingerprint'][:12]}...); use the same --data or another --out")
            self._resumed_settings(state)
        # a partial model (drag3dof store): its rows only, unconditional, the partner's scaler
        self.rows = image_rows(self.store_identity["rows"]) if "rows" in self.store_identity else None
        initial = None
        if config.init_from is not None and state is None:
            initial = load_model(config.init_from)
        for flag, on in (("--omega-from-torque", config.omega_from_torque),
                         ("--states-from-thrust", config.states_from_thrust)):
            if self.rows is not None and on:
                raise UserError(f"{flag}: a partial model keeps the scaled space of the model it composes with")
        if state is not None:  # the run's own scaled space, whatever it was made from
            self.scaler = load_model(out).scaler
        else:
            self.scaler = (initial.scaler if initial is not None
                           else _scaler_from(config, self.rows is not None) if self.rows is not None or config.scaler_from
                           else TrajectoryScaler.fit(train["z"], train["t_f"], train["limits"]))
            if config.omega_from_torque and self.scaler.rate_map is None:
                from ..dataset import TrajectoryStore

                rate_map = rate_map_of(TrajectoryStore.open(config.data).problems("converged")[0])
                try:
                    self.scaler = self.scaler.with_rate_map(train["z"], train["t_f"], rate_map)
                except ValueError as exc:
                    raise UserError(f"--omega-from-torque: {exc}") from None
            if config.states_from_thrust and self.scaler.vehicle is None:
                self.scaler = self._simulated_space(config, train)
        try:
            self.net_cfg = (NetConfig.from_dict(state["json"]["net"]) if state is not None
                            else initial.config if initial is not None else config.net_config(K, self.rows))
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"{config.out}: the saved run's network cannot be read ({str(exc)[:120]})") from None
        if self.rows is not None and config.t_f_held_below:
            raise UserError("--t-f-held-below: a partial model draws no t_f")
        if state is None and config.t_f_held_below is not None:
            self.net_cfg = replace(self.net_cfg, t_f_held_below=config.t_f_held_below)
        if state is None and config.t_f_head is not None:
            if self.rows is not None and config.t_f_head:
                raise UserError("--t-f-head: a partial model draws no t_f")
            self.net_cfg = replace(self.net_cfg, t_f_head=config.t_f_head)
        self.train, self.val = (_tensors(split, self.scaler, self.device, self.net_cfg.cond_state) for split in (train, val))
        self.schedule = cosine_schedule(1000)  # the one the checkpoint records and the samplers read
        self._build(lambda: EnergyModel(self.net_cfg, self.schedule).to(self.device), state)
        if initial is not None:  # the EMA starts from the same weights (a head added or dropped: the rest)
            weights = {k: v for k, v in initial.net.state_dict().items()
                       if self.net_cfg.t_f_head or not k.startswith("t_f_head.")}
            for net in (self.net, self.ema.module):
                lacking = [k for k in net.load_state_dict(weights, strict=False).missing_keys
                           if not k.startswith("t_f_head.")]
                if lacking:
                    raise UserError(f"--init-from {config.init_from}: its weights lack {lacking[0]}")
        if state is None and self.net_cfg.t_f_head and not (initial is not None and initial.config.t_f_head):
            self._fit_t_f_head()
        if self.rows is not None and config.physics_chain > 0:
            raise UserError("--physics-chain draws conditioned samples; a partial model has no condition")
        self.defect = None
        if config.physics > 0 or config.physics_chain > 0:
            from ..dataset import TrajectoryStore
            from .distill import DefectLoss

            self.defect = DefectLoss(self.scaler, TrajectoryStore.open(config.data).problems("converged"),
                                     self.device)
            self.clip = self.scaler.clip_x0()
        self.mask = torch.as_tensor(boundary_mask(K), device=self.device)
        self.derived = torch.as_tensor(self.scaler.derived(), device=self.device)  # known in every example
        self.t_f_entries = torch.zeros_like(self.mask)
        self.t_f_entries[TF_ROW] = True
        self.loss_rows = torch.ones(self.mask.shape[0], 1, dtype=torch.bool, device=self.device)
        if self.rows is not None:
            self.loss_rows = torch.zeros_like(self.loss_rows)
            self.loss_rows[list(self.rows)] = True
        self._check_memory()

    def _simulated_space(self, config: TrainConfig, train: dict) -> TrajectoryScaler:
        """The scaler with the states simulated from the thrust, by the store's vehicle."""
        from ..dataset import TrajectoryStore
        from ..torch_dynamics import Dynamics6DoF

        vehicle = Dynamics6DoF(TrajectoryStore.open(config.data).problems("converged")[0]).constants().numpy()
        try:
            return self.scaler.with_simulated_states(train["z"], train["t_f"], vehicle)
        except ValueError as exc:
            raise UserError(f"--states-from-thrust: {exc}") from None

    def loss_on(self, net: EnergyModel, x0: torch.Tensor, cond: torch.Tensor, g: torch.Generator,
                create_graph: bool) -> torch.Tensor:
        """Denoising loss |grad_x E(x_t) - noise|^2 over the entries that are not inpainted."""
        n = x0.shape[0]
        t = torch.randint(0, self.schedule.T, (n,), generator=g).to(self.device)
        noise = torch.randn(x0.shape, generator=g).to(self.device)
        c, inpainted = self._dropped(cond, g)
        sched = self.schedule
        ab = sched.alpha_bar.to(self.device)[t].view(-1, 1, 1)
        x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
        known = (self.mask[None] & inpainted.view(-1, 1, 1)) | self.derived[None]
        if self.net_cfg.t_f_held_below:  # as the samplers hold it (samplers.HeldRow)
            known = known | (self.t_f_entries[None] & (t < self.net_cfg.t_f_held_below).view(-1, 1, 1))
        x_t = torch.where(known, x0, x_t)
        eps = net.eps(x_t, t, c, create_graph=create_graph)
        weight = ((~known) & self.loss_rows[None]).float()
        if create_graph and self.config.t_f_weight != 1.0:
            weight = torch.cat([weight[:, :TF_ROW], weight[:, TF_ROW:] * self.config.t_f_weight], dim=1)
        loss = ((eps - noise) ** 2 * weight).sum() / weight.sum()
        if self.defect is not None and create_graph:  # training steps only: validation stays comparable
            x0_hat = torch.where(known, x0, self.clip((x_t - (1 - ab).sqrt() * eps) / ab.sqrt()))
            x0_hat = self._physics_t_f(x0_hat, x0)
            weight = ab.view(-1)
            if self.config.physics_t_max is not None:
                weight = weight * (t < self.config.physics_t_max).float()
            defect = self.defect.per_sample(x0_hat, self.config.physics_first_interval)
            loss = loss + self.config.physics * (weight * defect).mean()
        if self.config.physics_chain > 0 and create_graph:
            loss = loss + self.config.physics_chain * self._chain_defect(net, x0, c, noise, known, inpainted)
        return loss

    def _dropped(self, cond: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """The condition with the training's dropout (classifier-free guidance's unconditional
        examples, and vehicle-only ones: limits only) and which examples are inpainted."""
        n = cond.shape[0]
        conditioned = (torch.rand(n, generator=g) >= self.config.cond_dropout).to(self.device)
        if self.rows is not None:  # a partial model has no problem condition
            conditioned = torch.zeros_like(conditioned)
        c = cond * conditioned.view(-1, 1).float()
        inpainted = conditioned
        if self.net_cfg.cond_state:  # vehicle-only examples: limits only, nothing inpainted
            inpainted = conditioned & (torch.rand(n, generator=g) >= self.config.state_dropout).to(self.device)
            c = torch.cat([c[:, :N_COND], c[:, N_COND:] * inpainted.view(-1, 1).float()], dim=1)
        return c, inpainted

    @limited()  # a small MLP: one thread unless asked (threads.py), as the CLI runs the whole run
    def _fit_t_f_head(self, batch: int = 256, lr: float = 1e-3) -> None:
        """A new t_f head starts from the least-squares regression of the examples' scaled t_f
        row onto their condition, with the training's dropout (the energy reads the head only
        where the initial state is in the condition), by Adam with a cosine decay.
        Its denoising loss is the same regression weighted by alpha_bar / (1 - alpha_bar), but
        at the run's learning rate it would take thousands of steps of the whole network; this
        takes ~2 min (the shipped model: t_f 1.0-2.1 % off on six fresh seeds, the U-Net's
        4.0-6.7 %; docs/journal.md, session 24)."""
        head, steps = self.net.t_f_head, self.config.head_fit_steps
        g = torch.Generator().manual_seed(self.config.seed)
        opt = torch.optim.Adam(head.parameters(), lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1), eta_min=lr * 0.01)
        for _ in range(steps):
            idx = torch.randint(0, self.n_train, (batch,), generator=g).to(self.device)
            c, _ = self._dropped(self.train.cond[idx], g)
            loss = (head(c) - self.train.x[idx, TF_ROW]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        self.ema.module.t_f_head.load_state_dict(head.state_dict())

    def _physics_t_f(self, estimate: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """The estimate as the physics terms propagate it: at the example's own t_f (with drawn
        states the estimate's t_f let an inconsistent estimate hide its defect, t_f error 12.5 ->
        24.5 %), or at its own with physics_estimate_t_f (simulated states: t_f is part of what
        lands the simulation)."""
        if self.config.physics_estimate_t_f:
            if self.config.physics_t_f_detached:
                return torch.cat([estimate[:, :TF_ROW], estimate[:, TF_ROW:].detach()], dim=1)
            return estimate
        return torch.cat([estimate[:, :TF_ROW], x0[:, TF_ROW:]], dim=1)

    def _chain_defect(self, net: EnergyModel, x0: torch.Tensor, c: torch.Tensor, noise: torch.Tensor,
                      known: torch.Tensor, inpainted: torch.Tensor) -> torch.Tensor:
        """Mean dynamics defect of the samples the default DDIM's last physics_chain_steps steps draw
        (with the guidance physics_chain_guidance), from the batch's first inpainted
        examples, at most CHAIN_FRACTION of the batch, noised to the first of those steps (at
        each example's own t_f, as the x0 term)."""
        from ..sampling_plan import DDIM_SPACING, ddim_timesteps
        from .samplers import ddim_step, steps_of

        chosen = torch.nonzero(inpainted).view(-1)[: max(1, int(CHAIN_FRACTION * len(x0)))]
        if not len(chosen):
            return x0.new_zeros(())
        steps = ddim_timesteps(self.schedule.T, DDIM_STEPS, DDIM_SPACING)[-self.config.physics_chain_steps:]
        x0c, cc, kc = x0[chosen], c[chosen], known[chosen]
        if self.net_cfg.t_f_held_below > steps[0]:  # the samplers hold t_f over these steps
            kc = kc | self.t_f_entries[None]
        ab = self.schedule.alpha_bar.to(self.device)[steps[0]]
        x = torch.where(kc, x0c, ab.sqrt() * x0c + (1 - ab).sqrt() * noise[chosen])
        for j, i in enumerate(steps):
            eps = net.eps(x, steps_of(x, i), cc, create_graph=True, guidance=self.config.physics_chain_guidance)
            x = ddim_step(x, eps, self.schedule, i, steps[j + 1] if j + 1 < len(steps) else None, clip_x0=self.clip)
            x = torch.where(kc, x0c, x)
        x = self._physics_t_f(x, x0c)
        return self.defect.per_sample(x, self.config.physics_first_interval).mean()

    # --- the model's parts of the training loop ------------------------------------------
    def _probe_step(self, n: int) -> None:
        """The loss and weight gradients of a training step on n examples (memory measurement:
        touches no weight, gradient buffer or random state of the run)."""
        idx = torch.zeros(n, dtype=torch.long, device=self.device)
        loss = self.loss_on(self.net, self.train.x[idx], self.train.cond[idx], torch.Generator().manual_seed(0),
                            create_graph=True)
        torch.autograd.grad(loss, [p for p in self.net.parameters() if p.requires_grad])

    @property
    def n_train(self) -> int:
        return len(self.train.x)

    def batch_loss(self, idx: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        return self.loss_on(self.net, self.train.x[idx], self.train.cond[idx], g, create_graph=True)

    def validation_loss(self) -> float:
        """EMA network on a fixed subset of held-out problems with fixed noise (comparable over time)."""
        g = torch.Generator().manual_seed(12345)
        net = self.ema.module.eval()
        return mean_over_chunks(min(self.config.val_size, len(self.val.x)), 256,
                                lambda sl: self.loss_on(net, self.val.x[sl], self.val.cond[sl], g, create_graph=False))

    def save_files(self, train_meta: dict[str, Any]) -> dict[str, Any]:
        """The EMA model (model.json, model.safetensors), with its data and training summary."""
        meta = {"dataset": {"path": str(self.config.data), **self.store_identity,
                            "n_train": len(self.train.x), "n_val": len(self.val.x)},
                "train": train_meta}
        save_model(self.out, self.ema.module, self.scaler, meta)
        return {"dataset_fingerprint": self.fingerprint, "net": self.net_cfg.to_dict()}
