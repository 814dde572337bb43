"""The teacher's pairs a student is distilled from (distill.py): drawing, the chunked cache on
disk, and the identity checks that keep a cache from serving another teacher or store.

A pair is (start noise x_T, the teacher's deterministic DDIM sample from it) for a problem's
condition and boundary values, `noises` start noises per problem. The problems are those of a
store (the teacher's training store, and any --extra-data store); problems whose index is a
multiple of `val_every_index` are the validation set, as in training.

OUT/pairs/                  the pairs of the run's own store (a fine-tune, --init-from, uses
                            those of the run it started from: pairs_of)
    identity.json           what the pairs depend on (teacher weights hash, store fingerprint,
                            PAIR_SETTINGS) and the problems' indices in chunk order
    chunk_NNNNN.npz         one file per chunk of problems: an interrupted run keeps every
                            finished chunk, and each chunk has its own seeded generator
OUT/pairs-extra/FPR/        the same, for the problems of each extra store (FPR: its fingerprint)

Compatibility: pairs saved before identity.json listed the problems were drawn when T/W >= 1
was the only feasibility test; they keep that selection.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..errors import UserError
from ..layout import save_npz_atomic
from ..models import STUDENT_JSON
from ..sampling_plan import ddim_timesteps
from ..signals import stop_signals_as_interrupt
from .checkpoint import ModelError, write_json_atomic
from .representation import N_CHANNELS, condition_of
from .samplers import sample_ddim

PAIRS_DIR, EXTRA_PAIRS_DIR = "pairs", "pairs-extra"
# the settings of a distillation run the pairs depend on (part of their identity)
PAIR_SETTINGS = ("teacher_steps", "noises", "problems", "chunk", "seed", "val_every_index")


def teacher_pairs(teacher, problems: list, noises: int, steps: int, generator: torch.Generator) -> dict[str, np.ndarray]:
    """`noises` (start noise, teacher sample) pairs per problem, scaled, float32; the boundary
    values and conditions the teacher saw are kept with them."""
    reps = [p for p in problems for _ in range(noises)]
    scaler = teacher.scaler
    cond = condition_of(scaler, reps, teacher.config.cond_state)
    mask, values = scaler.boundary(reps)
    x_T = torch.randn((len(reps), N_CHANNELS, teacher.K), generator=generator)
    x0 = sample_ddim(teacher.eps_fn(cond), x_T, teacher.schedule, ddim_timesteps(teacher.schedule.T, steps),
                     generator=generator, inpaint=lambda x: torch.where(mask, values, x), clip_x0=scaler.clip_x0(),
                     held=teacher.held_row)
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


def pairs_of(run: Path) -> Path:
    """The pairs of a distill run: its own, or those of the run it was fine-tuned from."""
    seen = set()
    while not (run / PAIRS_DIR).is_dir() and run not in seen:
        seen.add(run)
        try:
            source = json.loads((run / STUDENT_JSON).read_text())["train"]["config"]["init_from"]
        except (OSError, ValueError, KeyError, TypeError):
            break
        if source is None:
            break
        run = Path(source)
    return run / PAIRS_DIR


def holds_pairs(out: Path) -> bool:
    """Whether a distill OUT holds a chunk of pairs (something to resume)."""
    return any((out / PAIRS_DIR).glob("chunk_*.npz")) or any((out / EXTRA_PAIRS_DIR).glob("*/chunk_*.npz"))


def check_same_run(out: Path, stored: dict[str, Any], now: dict[str, Any],
                   defaults: dict[str, Any] | None = None) -> None:
    """Refuse a run in `out` whose saved identity `stored` differs from `now` (a key missing
    from `stored` counts as its value in `defaults`)."""
    defaults = defaults or {}
    differ = [k for k, v in now.items() if stored.get(k, defaults.get(k)) != v]
    if differ:
        raise UserError(f"{out}: the run there was made with other "
                        + ", ".join(f"{k} ({stored.get(k, defaults.get(k))!r}, now {now[k]!r})" for k in differ)
                        + "; use the same teacher, data, pair and physics settings, or another --out")


@dataclass
class PairSource:
    """One store whose problems condition pairs, and where those pairs are kept."""

    store: Any  # dataset.TrajectoryStore
    pairs_dir: Path
    identity: dict[str, Any]  # what its pairs depend on (checked against pairs_dir/identity.json)
    index: np.ndarray | None = None  # the problems' indices in the store, in chunk order
    problems: list | None = None


class PairCache:
    """The teacher's pairs of one distillation run in `out`: the run's store first, then each
    extra store. `settings` holds the PAIR_SETTINGS of the run."""

    def __init__(self, teacher, teacher_sha256: str, store, extra_stores: list, out: Path,
                 settings: dict[str, Any], init_from: Path | None = None) -> None:
        self.teacher = teacher
        self.out = out
        self.settings = {name: settings[name] for name in PAIR_SETTINGS}
        self.pairs_dir = pairs_of(init_from) if init_from is not None else out / PAIRS_DIR
        identity = lambda s: {"teacher_sha256": teacher_sha256, "dataset_fingerprint": s.fingerprint(),  # noqa: E731
                              **self.settings}
        self.identity = identity(store)
        self.sources = [PairSource(store, self.pairs_dir, self.identity)]
        for extra in extra_stores:
            ident = identity(extra)
            self.sources.append(PairSource(extra, out / EXTRA_PAIRS_DIR / ident["dataset_fingerprint"][:16], ident))

    # --- the problems ---------------------------------------------------------------------
    def select_problems(self) -> None:
        """Each source's problems, in chunk order. The list is saved with the pairs' identity
        when the first chunk is written and read back from there afterwards, so that a later
        change of what counts as infeasible (feasibility.py) cannot remap chunks to other
        problems. Pairs saved without the list were drawn when T/W >= 1 was the only test."""
        K = self.teacher.K
        for src in self.sources:
            index = src.store.read(None, fields=["index"])["index"]
            problems = src.store.problems(None)
            saved = self.saved_identity(src)
            if saved is not None and "problem_indices" in saved:
                position = {int(i): k for k, i in enumerate(index)}
                keep = [position[int(i)] for i in saved["problem_indices"]]
            else:
                feasible = ((lambda p: p.thrust_to_weight >= 1.0) if saved is not None
                            else (lambda p: p.infeasibility_reason() is None))
                keep = [i for i, p in enumerate(problems) if feasible(p) and p.K == K]
                if self.settings["problems"] is not None:
                    keep = keep[: self.settings["problems"]]
            if len(keep) < 2:
                raise UserError(f"{src.store.path}: needs at least 2 feasible problems with K = {K}, has {len(keep)}")
            src.index, src.problems = index[keep], [problems[i] for i in keep]

    # --- drawing --------------------------------------------------------------------------
    def n_chunks(self, src: PairSource) -> int:
        return -(-len(src.problems) // self.settings["chunk"])

    @staticmethod
    def chunk_path(src: PairSource, c: int) -> Path:
        return src.pairs_dir / f"chunk_{c:05d}.npz"

    def make(self, progress: Callable[[int, int], None] | None = None) -> None:
        """Every chunk of teacher pairs not on disk yet (each chunk from its own seeded
        generator, so the pairs do not depend on where a run was interrupted)."""
        s = self.settings
        total, done = sum(self.n_chunks(src) for src in self.sources), 0
        with stop_signals_as_interrupt():
            for k, src in enumerate(self.sources):
                src.pairs_dir.mkdir(parents=True, exist_ok=True)
                self._write_identity_if_new(src)
                for c in range(self.n_chunks(src)):
                    path = self.chunk_path(src, c)
                    if not path.is_file():
                        sl = slice(c * s["chunk"], (c + 1) * s["chunk"])
                        # the base store's chunks keep their seeds; each extra store's have their own
                        g = torch.Generator().manual_seed(s["seed"] * 1_000_003 + c + k * 1_000_000_007)
                        arrays = teacher_pairs(self.teacher, src.problems[sl], s["noises"], s["teacher_steps"], g)
                        arrays["index"] = np.repeat(src.index[sl], s["noises"])
                        save_npz_atomic(path, **arrays)
                    done += 1
                    if progress:
                        progress(done, total)

    @staticmethod
    def saved_identity(src: PairSource) -> dict[str, Any] | None:
        path = src.pairs_dir / "identity.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def _write_identity_if_new(self, src: PairSource) -> None:
        saved = self.saved_identity(src)
        if saved is not None:
            check_same_run(self.out, saved, src.identity)
        else:
            write_json_atomic(src.pairs_dir / "identity.json",
                              {**src.identity, "problem_indices": [int(i) for i in src.index]})

    # --- reading --------------------------------------------------------------------------
    def load(self, device: torch.device, with_optima: bool = False) -> tuple[Pairs, Pairs]:
        """Every source's pairs on `device`, split into (training, validation) by problem index;
        `with_optima`: with the optimizer's solution of each pair's problem (optima_of)."""
        every = [self._load_source(src, device, with_optima) for src in self.sources]
        return Pairs.concatenate([train for train, _ in every]), Pairs.concatenate([val for _, val in every])

    def _load_source(self, src: PairSource, device: torch.device, with_optima: bool) -> tuple[Pairs, Pairs]:
        parts = []
        for c in range(self.n_chunks(src)):
            try:
                with np.load(self.chunk_path(src, c), allow_pickle=False) as f:
                    parts.append({k: f[k] for k in ("x_T", "cond", "values", "x0", "index")})
            except (OSError, ValueError, KeyError) as exc:
                raise ModelError(f"{self.chunk_path(src, c)}: unreadable teacher pairs ({exc}); remove it and "
                                 f"rerun to regenerate it") from None
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        pair_index = arrays.pop("index")
        is_val = pair_index % self.settings["val_every_index"] == 0
        if is_val.all() or not is_val.any():  # tiny runs: keep at least one pair of each
            is_val = np.zeros(len(is_val), bool)
            is_val[0] = True
        tensors = {k: torch.as_tensor(v, device=device) for k, v in arrays.items()}
        if with_optima:
            tensors["optimum"], tensors["has_optimum"] = self.optima_of(src.store, pair_index, device)
        every = Pairs(**tensors)
        return (every.take(torch.as_tensor(~is_val, device=device)),
                every.take(torch.as_tensor(is_val, device=device)))

    def optima_of(self, store, pair_index: np.ndarray, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """The scaled optimizer solution of each pair's problem (zeros where it did not converge)."""
        done = store.read("converged", fields=["index", "z", "t_f"])
        row = {int(i): k for k, i in enumerate(done["index"])}
        where = np.array([row.get(int(i), -1) for i in pair_index])
        has = where >= 0
        optimum = torch.zeros((len(pair_index), N_CHANNELS, self.teacher.K), dtype=torch.float32)
        if has.any():
            optimum[torch.as_tensor(has)] = self.teacher.scaler.encode(done["z"][where[has]], done["t_f"][where[has]])
        return optimum.to(device), torch.as_tensor(has, device=device)
