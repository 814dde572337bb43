"""Initial guesses for `generate`: what a source of them offers, and its lazy task list.

The store knows nothing of where guesses come from. A later stage builds the source and passes
it in: `trajdiffuser.warm_starts.WarmStarts` draws them from TrajDiffuser (`generate
--warm-start`). The guess travels in the task (Task.warm_start), so workers, local or on a Ray
cluster, need nothing but the optimizer; a worker falls back to the cold start when the warm
start does not converge (records.solve_task).
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence, runtime_checkable

from .records import Task


@runtime_checkable
class InitialGuesses(Protocol):
    """A source of SCvx initial guesses for a generation."""

    # recorded in the store's identity under "warm_start" (JSON), so that a resume with another
    # source, or a cold resume of a warm store, is refused; the same source must give the same
    # guess for (root seed, index) on every run, or a resumed store is not the uninterrupted one
    identity: dict[str, Any]

    def check(self, K: int) -> None:
        """Raise a UserError if this source cannot guess for problems of K nodes (called
        before the store is made)."""

    def tasks(self, tasks: Sequence[Task]) -> Iterable[Task]:
        """`tasks`, each with its `warm_start` set (or left cold), in order and sized (len):
        a list, or GuessedTasks to make each guess only when its task is taken."""


class GuessedTasks:
    """`tasks`, each passed through `attach` only when an executor takes it (a sized iterable,
    so a long run does not wait for every guess before the first solve)."""

    def __init__(self, tasks: Sequence[Task], attach: Callable[[Task], Task]) -> None:
        self._tasks, self._attach = tasks, attach

    def __len__(self) -> int:
        return len(self._tasks)

    def __iter__(self) -> Iterator[Task]:
        return (self._attach(task) for task in self._tasks)
