"""How many threads TrajDiffuser's numerical work may use: the one place for that rule.

Everything TrajDiffuser computes is small (a 17 x 20 network pass, a banded solve, a conic
subproblem with ~800 variables), so BLAS (OpenBLAS) and torch's OpenMP pool run with ONE
thread by default. On a shared 2-core machine their default of one thread per core does not
just fail to help: idle pool threads spin-wait for work, and when another process owns a core
each small call waits for a descheduled thread (measured 20-90x slower: `land` 8 s instead of
0.1 s, a training step 12.8 s instead of 0.14 s; docs/benchmarks.md, "Under load").

More threads help only large batches on an otherwise idle machine; a user who wants them sets
`TRAJDIFFUSER_THREADS=N` or passes `--threads N`. Pools of more than one thread are then told
not to spin (`OMP_WAIT_POLICY=PASSIVE`, set before OpenMP starts, i.e. by the CLI).
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from typing import Iterator

from .checks import is_int

ENV_VAR = "TRAJDIFFUSER_THREADS"
DEFAULT_THREADS = 1
MAX_THREADS = 256
# the pools that read these at start-up (a library loaded later in the process, or a child process)
_POOL_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_inside = threading.local()  # a hot path inside another (land -> solve) keeps the outer policy
_process_threads: int | None = None  # set by limit_process: the whole process already runs this policy


def resolve_threads(threads: int | None = None) -> int:
    """`threads` if given, else $TRAJDIFFUSER_THREADS, else DEFAULT_THREADS (1)."""
    from .errors import UserError

    if threads is None:
        text = os.environ.get(ENV_VAR, "").strip()
        if not text:
            return DEFAULT_THREADS
        try:
            threads = int(text)
        except ValueError:
            raise UserError(f"{ENV_VAR} must be an integer in [1, {MAX_THREADS}], got {text[:40]!r}") from None
    if not is_int(threads, 1, MAX_THREADS):
        raise UserError(f"threads must be an integer in [1, {MAX_THREADS}], got {str(threads)[:40]}")
    return threads


def limit_process(threads: int | None = None) -> int:
    """Set the whole process's policy (the CLI calls this once, first): the pools already loaded
    are limited now, the ones loaded later (torch, scipy's OpenBLAS) and child processes read
    the environment. Returns the thread count."""
    global _process_threads
    n = resolve_threads(threads)
    for var in _POOL_ENV:
        os.environ[var] = str(n)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ[ENV_VAR] = str(n)
    from threadpoolctl import threadpool_limits

    threadpool_limits(n)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    _process_threads = n
    return n


@contextlib.contextmanager
def limited(threads: int | None = None) -> Iterator[int]:
    """Run a hot path (solve, land, sample, a training run) under the policy, restoring the
    caller's settings afterwards. Import the libraries the block uses before entering: a BLAS
    loaded inside the block is limited by the environment only."""
    n = resolve_threads(threads)
    if getattr(_inside, "depth", 0) or n == _process_threads:
        # inside another hot path, or the process runs this policy already (the CLI, a
        # dataset worker: libraries loaded later read it from the environment): ~1 ms saved
        yield n
        return
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    with threadpool_limits(n):
        if torch is not None and before != n:
            torch.set_num_threads(n)
        _inside.depth = 1
        try:
            yield n
        finally:
            _inside.depth = 0
            if torch is not None and before != n:
                torch.set_num_threads(before)
