"""Executors: run `solve_task` over many tasks and yield records as they finish.

Both executors share one contract, `run(tasks) -> iterator of records` (any order), and both
take tasks from `tasks` (a sized iterable) only as a worker frees up, so tasks whose warm start
is drawn on demand (warm.py) are drawn just in time; and both
turn a task that crashes its worker or overruns the hard time limit into a failure record,
so one bad problem never stops a run.

* LocalExecutor: W worker processes, each fed one task at a time over a pipe. A hand-rolled
  pool rather than concurrent.futures, because a hung task must be killable on its own (a
  ProcessPoolExecutor can only be torn down whole). Workers import the optimizer once and
  reuse its compiled subproblem; each runs BLAS/OpenMP with one thread.
* RayExecutor: the same tasks as Ray remote functions on a cluster (`ray.init(address=...)`)
  or on a local Ray instance.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from multiprocessing.connection import wait
from typing import Any, Callable, Collection, Iterator

from ..errors import UserError
from .records import Task, empty_record, solve_task, task_problem

# a worker's BLAS/OpenMP pools get one thread, so W workers use W cores, not W x cores
_THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                "NUMBA_NUM_THREADS")}


def limit_threads() -> None:
    os.environ.update(_THREAD_ENV)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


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
    from .. import optimizer  # noqa: F401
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
    """Tasks as Ray remote functions; at most `in_flight` outstanding at once."""

    name = "ray"

    def __init__(self, address: str | None, workers: int | None, hard_limit_s: float) -> None:
        try:
            import ray
        except ImportError:
            raise UserError("--executor ray needs Ray: pip install 'trajdiffuser[cluster]'") from None
        self._ray = ray
        self.address = address
        self.workers = workers
        self.hard_limit_s = hard_limit_s

    def _init(self) -> int:
        ray = self._ray
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "runtime_env": {"env_vars": _THREAD_ENV}}
            if self.address:
                ray.init(address=self.address, **kwargs)
            else:  # a local instance sized to the requested workers
                ray.init(num_cpus=self.workers or os.cpu_count(), **kwargs)
        return max(int(ray.cluster_resources().get("CPU", 1)), 1)

    def run(self, tasks: Collection[Task]) -> Iterator[dict[str, Any]]:
        ray = self._ray
        cpus = self._init()
        in_flight = cpus if self.workers is None else min(self.workers, cpus)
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


def _ray_solve(task: Task) -> dict[str, Any]:
    limit_threads()
    return solve_task(task)


def make_executor(kind: str, workers: int, hard_limit_s: float, ray_address: str | None = None,
                  task_fn: TaskFn = solve_task):
    if kind == "local":
        return LocalExecutor(workers, hard_limit_s, task_fn)
    if kind == "ray":
        return RayExecutor(ray_address, workers, hard_limit_s)
    raise UserError(f"executor '{kind}' is not known (allowed: local, ray)")
