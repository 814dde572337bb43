"""Executors: run `solve_task` over many tasks and yield records as they finish.

Both executors share one contract, `run(tasks) -> iterator of records` (any order), and both
take tasks from `tasks` (a sized iterable) only as a worker frees up, so tasks whose warm start
is drawn on demand (guesses.GuessedTasks) are drawn just in time; and both
turn a task that crashes its worker or overruns the hard time limit into a failure record,
so one bad problem never stops a run.

* LocalExecutor: W worker processes, each fed one task at a time over a pipe. A hand-rolled
  pool rather than concurrent.futures, because a hung task must be killable on its own (a
  ProcessPoolExecutor can only be torn down whole). Workers import the optimizer once and
  reuse its compiled subproblem; each runs BLAS/OpenMP with one thread.
* RayExecutor: the same tasks as Ray remote functions on a Ray cluster (--ray-address,
  RAY_ADDRESS, or one `ray start` started on this machine) or on a private local instance.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import signal
import socket
import time
from multiprocessing.connection import wait
from typing import Any, Callable, Collection, Iterator

from ..errors import UserError
from .records import Task, empty_record, solve_task, task_problem

# a worker's BLAS/OpenMP pools get one thread, so W workers use W cores, not W x cores
_THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                "NUMBA_NUM_THREADS")}


def limit_threads() -> None:
    """A worker's policy, once: one thread (threads.py), so solves pay no per-call limit."""
    os.environ.update(_THREAD_ENV)
    from ..threads import limit_process

    limit_process(1)


def failure_record(task: Task, status: str, wall_s: float) -> dict[str, Any]:
    try:
        problem = task_problem(task)
    except Exception:  # the record is still written, without its problem fields
        problem = None
    return empty_record(task.index, task.K, problem, status, wall_s)


# ---------------------------------------------------------------------------------------
# local process pool
# ---------------------------------------------------------------------------------------

TaskFn = Callable[[Task], dict[str, Any]]


def _worker_main(conn, task_fn: TaskFn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    limit_threads()
    # import the optimizer before the first task arrives, while the parent may still be busy
    # (loading the model of a warm-started run): the two overlap instead of adding up
    importlib.import_module("trajdiffuser.optimizer")
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        record = task_fn(task)
        try:
            conn.send(record)
        except (BrokenPipeError, OSError):  # the parent is gone (killed); nothing to report to
            return


class _Worker:
    def __init__(self, ctx, task_fn: TaskFn) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, task_fn), daemon=True)
        self.process.start()
        child.close()
        self.task: Task | None = None
        self.started = 0.0

    def submit(self, task: Task) -> None:
        self.task, self.started = task, time.perf_counter()
        self.conn.send(task)

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=5)
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout=2)
        if self.process.is_alive():
            self.kill()


class LocalExecutor:
    """A pool of `workers` processes; `hard_limit_s` kills a task that runs longer.
    `task_fn` (a module-level function, default solve_task) is what each worker runs."""

    name = "local"

    def __init__(self, workers: int, hard_limit_s: float, task_fn: TaskFn = solve_task) -> None:
        if workers < 1:
            raise UserError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.hard_limit_s = hard_limit_s
        self.task_fn = task_fn
        # spawn: a clean interpreter per worker (no fork of the parent's threads or progress bar)
        self._ctx = mp.get_context("spawn")

    def run(self, tasks: Collection[Task]) -> Iterator[dict[str, Any]]:
        pool = [_Worker(self._ctx, self.task_fn) for _ in range(min(self.workers, max(len(tasks), 1)))]
        queue = iter(tasks)
        try:
            for w in pool:
                _submit_next(w, queue)
            while any(w.task is not None for w in pool):
                yield from self._collect(pool, queue)
        finally:
            for w in pool:
                w.stop() if w.task is None else w.kill()

    def _collect(self, pool: list[_Worker], queue: Iterator[Task]) -> Iterator[dict[str, Any]]:
        busy = [w for w in pool if w.task is not None]
        ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=0.5)
        now = time.perf_counter()
        for i, w in enumerate(pool):
            if w.task is None:
                continue
            record, lost = None, True  # lost: the worker died or hangs and must be replaced
            if w.conn in ready:
                try:
                    record, lost = w.conn.recv(), False
                except (EOFError, OSError):
                    record = failure_record(w.task, "crashed", now - w.started)
            elif w.process.sentinel in ready or not w.process.is_alive():
                record = failure_record(w.task, "crashed", now - w.started)
            elif now - w.started > self.hard_limit_s:
                record = failure_record(w.task, "time_limit", now - w.started)
            if record is None:
                continue
            if lost:
                w.kill()
                w = pool[i] = _Worker(self._ctx, self.task_fn)
            else:
                w.task = None
            _submit_next(w, queue)
            yield record


def _submit_next(worker: _Worker, queue: Iterator[Task]) -> None:
    task = next(queue, None)
    if task is not None:
        worker.submit(task)


# ---------------------------------------------------------------------------------------
# Ray
# ---------------------------------------------------------------------------------------

class RayExecutor:
    """Tasks as Ray remote functions; at most `in_flight` outstanding at once.

    Where they run follows `ray.init`'s own rules: at `address` (--ray-address) if given
    ("auto": the cluster running on this machine, "local": a private instance); else on the
    cluster Ray finds by itself (RAY_ADDRESS, which `ray job submit` sets, or the latest one
    `ray start` started on this machine); else on a private local instance of `workers` CPUs
    (all CPUs when None). In flight: `workers` tasks, never more than the cluster's CPUs,
    and the cluster's CPUs when `workers` is None."""

    name = "ray"
    connect_timeout_s = 10.0  # a cluster address that does not answer by then is refused

    def __init__(self, address: str | None, workers: int | None, hard_limit_s: float) -> None:
        try:
            import ray
        except ImportError:
            raise UserError("--executor ray needs Ray: pip install 'trajdiffuser[cluster]'") from None
        if workers is not None and workers < 1:
            raise UserError(f"workers must be >= 1, got {workers}")
        self._ray = ray
        self.address = address or None
        self.workers = workers
        self.hard_limit_s = hard_limit_s
        self.in_flight: int | None = None  # set by run(): the concurrency it used
        # the cluster to join (what a bare ray.init() would join when no address is given);
        # None or "local": a private instance. Checked now, before any progress is shown.
        self._target = None
        if not ray.is_initialized():
            self._target = self.address or _ray_cluster_to_join()
            if self._target not in (None, "local"):
                _check_reachable(self._target, "--ray-address" if self.address else _where_found(self._target),
                                 self.connect_timeout_s)

    def _init(self) -> int:
        ray = self._ray
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "runtime_env": {"env_vars": _THREAD_ENV}}
            target = self._target
            try:
                if target is None or target == "local":  # a private instance, sized to the workers
                    ray.init(address="local", num_cpus=self.workers or os.cpu_count(), **kwargs)
                else:  # an existing cluster has its own size: no num_cpus
                    ray.init(address=self.address, **kwargs)  # None: Ray's own auto-detection
            except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
                if target is None or target == "local":
                    raise UserError(f"cannot start a local Ray instance: {_first_sentence(exc)}") from None
                shown = target if target != _LET_RAY_DECIDE else "found by ray.init()"
                raise UserError(f"cannot connect to the Ray cluster ({shown}): {_first_sentence(exc)}") from None
        return max(int(ray.cluster_resources().get("CPU", 1)), 1)

    def run(self, tasks: Collection[Task]) -> Iterator[dict[str, Any]]:
        ray = self._ray
        cpus = self._init()
        in_flight = self.in_flight = cpus if self.workers is None else min(self.workers, cpus)
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_solve)
        queue = iter(tasks)
        pending: dict[Any, tuple[Task, float]] = {}
        exhausted = False
        try:
            while not exhausted or pending:
                while not exhausted and len(pending) < in_flight:
                    task = next(queue, None)
                    if task is None:
                        exhausted = True
                        break
                    pending[remote.remote(task)] = (task, time.perf_counter())
                done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                now = time.perf_counter()
                for ref in done:
                    task, started = pending.pop(ref)
                    try:
                        yield ray.get(ref)
                    except (ray.exceptions.RayError, ray.exceptions.RayTaskError):
                        yield failure_record(task, "crashed", now - started)
                for ref, (task, started) in list(pending.items()):
                    if now - started > self.hard_limit_s:
                        ray.cancel(ref, force=True)
                        pending.pop(ref)
                        yield failure_record(task, "time_limit", now - started)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)


_LET_RAY_DECIDE = "auto-detect"  # Ray's internals moved: call ray.init() bare and let it choose


def _ray_cluster_to_join() -> str | None:
    """The cluster a bare `ray.init()` joins: RAY_ADDRESS, else the one `ray start` last started
    on this machine (the address file in Ray's temp dir); None when there is none."""
    address = os.environ.get("RAY_ADDRESS")
    if address:
        return address
    try:  # Ray's own lookup of the `ray start` address file, so both agree on what is found
        from ray._private.services import find_bootstrap_address

        return find_bootstrap_address(None)
    except Exception:
        return _LET_RAY_DECIDE


def _where_found(address: str) -> str:
    if os.environ.get("RAY_ADDRESS") == address:
        return "RAY_ADDRESS"
    return "the address `ray start` left on this machine"


def _check_reachable(address: str, source: str, timeout_s: float) -> None:
    """Fail in seconds: ray.init retries an address that does not answer for many minutes.
    Checks host:port and ray://host:port; other forms ("auto", ...) are left to Ray."""
    scheme, sep, rest = address.rpartition("://")
    if sep and scheme != "ray":
        return
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        raise UserError(f"no Ray cluster answers at {address} ({source}): {reason}; start one with "
                        f"`ray start --head`, or pass --ray-address local for a private instance") from None


def _first_sentence(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else type(exc).__name__
    head, dot, _ = text.partition(". ")
    text = head + dot.strip()
    return text if len(text) <= 200 else text[:197] + "..."


def _ray_solve(task: Task) -> dict[str, Any]:
    limit_threads()
    return solve_task(task)


def make_executor(kind: str, workers: int | None, hard_limit_s: float, ray_address: str | None = None,
                  task_fn: TaskFn = solve_task):
    if kind == "local":
        return LocalExecutor(workers, hard_limit_s, task_fn)
    if kind == "ray":
        return RayExecutor(ray_address, workers, hard_limit_s)
    raise UserError(f"executor '{kind}' is not known (allowed: local, ray)")
