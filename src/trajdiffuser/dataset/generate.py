"""`generate`: solve problems 0 .. n-1 of a root seed into a store, resuming where it stopped.

One process (this one) writes; executors only compute. Finished records are buffered and
committed in batches (every `flush_every` records or `flush_interval_s` seconds), so a kill
loses at most one batch of work and never the store's consistency (see store.py).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .. import __version__
from ..dynamics import DragPD
from ..optimizer import Settings
from ..problem import PAPER_DISTRIBUTION, Distribution, Problem, StcAoa, check_root_seed
from ..signals import stop_signals_as_interrupt
from .executors import make_executor
from .records import DRAG_ROWS, PROBLEM_VECTOR_FIELDS, START_CODES, START_NAMES, STATUS_CODES, STATUS_NAMES, Task
from .guesses import InitialGuesses
from .store import StoreError, TrajectoryStore

ProgressFn = Callable[[int, int, dict[str, int]], None]


@dataclass(frozen=True)
class GenerateConfig:
    n: int
    seed: int
    out: str | Path
    workers: int | None = 2  # None: the Ray executor uses the cluster's CPUs (the local one needs a number)
    executor: str = "local"  # local | ray
    ray_address: str | None = None
    solver: str = "clarabel"
    stc_aoa: bool = False  # add the paper's angle-of-attack cSTC (V_alpha = 2, 10 deg) to every problem
    K: int = 20
    time_limit_s: float = 20.0  # per problem; a worker past 2x this (+10 s) is killed
    flush_every: int = 64
    flush_interval_s: float = 5.0
    hard_limit_s: float | None = None  # default 2 * time_limit_s + 10
    dynamics: str = "6dof"  # 6dof: solve by SCvx | drag3dof: simulate the paper's 3-DoF drag model
    distribution: Distribution = PAPER_DISTRIBUTION  # the ranges problems are drawn from

    def __post_init__(self) -> None:
        check_root_seed(self.seed)  # refused here, before a store is made, not in every worker
        if self.dynamics not in DYNAMICS:
            raise StoreError(f"--dynamics '{self.dynamics}' is not known (allowed: {', '.join(DYNAMICS)})")
        if self.dynamics == "drag3dof" and self.stc_aoa:
            raise StoreError("--stc-aoa applies to the 6dof optimizer only, not to --dynamics drag3dof")


DYNAMICS = ("6dof", "drag3dof")


@dataclass
class GenerateSummary:
    path: str
    n_requested: int
    n_skipped: int  # already in the store (resume)
    n_solved: int  # solved by this run
    counts: dict[str, int] = field(default_factory=dict)  # this run's records by status
    starts: dict[str, int] = field(default_factory=dict)  # this run's converged records by how they started
    wall_s: float = 0.0
    interrupted: bool = False

    @property
    def rate_converged(self) -> float:
        return self.counts.get("converged", 0) / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "rate_converged_per_s": self.rate_converged}


class Interrupted(Exception):
    """Ctrl-C (or SIGTERM) during generation; everything finished before it was committed."""

    def __init__(self, summary: GenerateSummary) -> None:
        super().__init__("interrupted")
        self.summary = summary


def store_identity(config: GenerateConfig, guesses: InitialGuesses | None = None) -> dict[str, Any]:
    """What a store records about how its records were made (see store.IDENTITY_KEYS);
    `guesses`: the source of the initial guesses (stores without one, older ones included,
    have none)."""
    settings = dataclasses.asdict(Settings(solver=config.solver))
    settings.pop("time_limit_s")  # how long we wait is not part of what a record is
    template = Problem(r0=(1.0, 0.0, 0.0), v0=(0.0, 0.0, 0.0), q0=(1.0, 0.0, 0.0, 0.0), omega0=(0.0, 0.0, 0.0),
                       m_wet=2.0, m_dry=1.0, T_min=0.5, T_max=5.0, delta_max_deg=20.0, K=config.K,
                       stc_aoa=StcAoa() if config.stc_aoa else None).to_dict()
    for name, _ in PROBLEM_VECTOR_FIELDS:  # per-record fields are not part of the template
        template.pop(name)
    identity = {"root_seed": int(config.seed), "distribution": config.distribution.to_dict(),
                "problem_template": template, "settings": settings, "K": int(config.K)}
    if config.dynamics == "drag3dof":  # (6dof stores, older ones included, carry no such key)
        identity.update(dynamics="drag3dof", settings=DragPD(K=config.K).to_dict(), rows=list(DRAG_ROWS))
    if guesses is not None:
        identity["warm_start"] = guesses.identity
    return identity


def open_or_create(config: GenerateConfig, guesses: InitialGuesses | None = None) -> TrajectoryStore:
    """The store at config.out: created if absent or an empty directory, else opened and
    checked to be ours, intact and made with the same arguments. Nothing is written to a
    path that fails these checks."""
    out = Path(config.out)
    identity = store_identity(config, guesses)
    if out.exists() and not out.is_dir():
        raise StoreError(f"{out}: exists and is a file, not a dataset store")
    if out.is_dir() and any(out.iterdir()):
        store = TrajectoryStore.open(out, mode="r+")
        store.check_identity(identity)
        if config.n > int(store.meta.get("n_requested") or 0):
            store.update_meta(n_requested=int(config.n))
        return store
    return TrajectoryStore.create(out, {**identity, "n_requested": int(config.n), "code_version": __version__})


def pending_tasks(store: TrajectoryStore, config: GenerateConfig) -> list[Task]:
    """The tasks of the indices the store does not hold yet, and of those it holds as `crashed`
    (their worker died: solved again, each overwriting its row; see store.done_indices), cold
    (a source of initial guesses adds them)."""
    done = set(store.done_indices().tolist())
    return config_tasks(config, [i for i in range(config.n) if i not in done])


def config_tasks(config: GenerateConfig, indices: Iterable[int]) -> list[Task]:
    """The tasks of problems `indices` of config.seed, each solved as `generate` solves it (the
    one place a record's problem and settings are made; records.solve_task runs one)."""
    identity = store_identity(config)
    settings = {**identity["settings"], "time_limit_s": config.time_limit_s}
    stc = identity["problem_template"]["stc_aoa"]
    drag = identity["settings"] if config.dynamics == "drag3dof" else None
    return [Task(config.seed, i, identity["distribution"], settings, stc, config.K, drag) for i in indices]


def generate(config: GenerateConfig, progress: ProgressFn | None = None, task_fn=None,
             guesses: InitialGuesses | None = None) -> GenerateSummary:
    """Run (or resume) a generation; raises Interrupted on Ctrl-C after committing.
    `guesses`: where each problem's initial guess comes from (guesses.InitialGuesses, e.g.
    trajdiffuser.warm_starts.WarmStarts); None: the cold start. `task_fn` replaces the
    per-problem work of the local executor (tests inject failures)."""
    if config.n < 1:
        raise StoreError(f"--n must be >= 1, got {config.n}")
    if guesses is not None:
        if config.dynamics == "drag3dof":
            raise StoreError("--warm-start applies to the 6dof optimizer only, not to --dynamics drag3dof")
        guesses.check(config.K)
    t0 = time.perf_counter()
    hard_limit = config.hard_limit_s or 2 * config.time_limit_s + 10.0
    # the executor first: a cluster that cannot be reached is refused before a store is made
    executor = make_executor(config.executor, config.workers, hard_limit, config.ray_address,
                             **({"task_fn": task_fn} if task_fn else {}))
    store = open_or_create(config, guesses)
    tasks = pending_tasks(store, config)
    summary = GenerateSummary(str(store.path), config.n, n_skipped=config.n - len(tasks), n_solved=0,
                              counts={name: 0 for name in STATUS_CODES}, starts={name: 0 for name in START_CODES})
    if guesses is not None:
        tasks = guesses.tasks(tasks)
    writer = _BatchWriter(store, config)
    if progress:
        progress(0, len(tasks), summary.counts)
    try:
        with stop_signals_as_interrupt():
            for record in (executor.run(tasks) if tasks else ()):
                writer.add(record)
                summary.n_solved += 1
                name = STATUS_NAMES[int(record["status"])]
                summary.counts[name] = summary.counts.get(name, 0) + 1
                if name == "converged":
                    start = START_NAMES[int(record.get("start", 0))]
                    summary.starts[start] = summary.starts.get(start, 0) + 1
                if progress:
                    progress(summary.n_solved, len(tasks), summary.counts)
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        writer.flush()
        summary.wall_s = time.perf_counter() - t0
        store.update_meta(generation=_generation_meta(config, executor, summary))
    if summary.interrupted:
        raise Interrupted(summary)
    return summary


class _BatchWriter:
    def __init__(self, store: TrajectoryStore, config: GenerateConfig) -> None:
        self.store, self.config = store, config
        self.buffer: list[dict[str, Any]] = []
        self.last_flush = time.perf_counter()

    def add(self, record: dict[str, Any]) -> None:
        self.buffer.append(record)
        if (len(self.buffer) >= self.config.flush_every
                or time.perf_counter() - self.last_flush >= self.config.flush_interval_s):
            self.flush()

    def flush(self) -> None:
        if self.buffer:
            self.store.append(self.buffer)
            self.buffer = []
        self.last_flush = time.perf_counter()


def _generation_meta(config: GenerateConfig, executor, summary: GenerateSummary) -> dict[str, Any]:
    workers = getattr(executor, "in_flight", None) or config.workers  # Ray: the cluster's CPUs by default
    return {"last_run": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "executor": executor.name,
            "workers": workers, "solved": summary.n_solved, "wall_s": round(summary.wall_s, 3),
            "interrupted": summary.interrupted, "code_version": __version__,
            "time_limit_s": config.time_limit_s, "converged_by_start": summary.starts}

