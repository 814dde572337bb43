"""Progress display for long runs (rich): a live bar with rate, ETA and outcome counts on a
terminal; on a pipe or file, a plain line every 10 % so logs stay readable."""

from __future__ import annotations

import sys
import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class CountsProgress:
    """Callable progress(done, total, counts) for generation-style runs; use as a context manager."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.console = Console(stderr=True)
        self.live = self.console.is_terminal
        self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"),
                             TimeRemainingColumn(), console=self.console, disable=not self.live)
        self._task = None
        self._t0 = time.perf_counter()
        self._last_logged = -1

    def __enter__(self) -> "CountsProgress":
        self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        self._bar.stop()

    def __call__(self, done: int, total: int, counts: dict[str, int]) -> None:
        elapsed = max(time.perf_counter() - self._t0, 1e-9)
        converged = counts.get("converged", 0)
        failed = done - converged
        rate = f"{done / elapsed:.2f} solves/s, {converged / elapsed:.2f} converged/s"
        desc = f"{self.label}: {converged} converged, {failed} not"
        if self._task is None:
            self._task = self._bar.add_task(desc, total=total, rate=rate)
        self._bar.update(self._task, completed=done, total=total, description=desc, rate=rate)
        if not self.live:
            decile = done * 10 // max(total, 1)
            if decile != self._last_logged or done == total:
                self._last_logged = decile
                eta = (total - done) / (done / elapsed) if done else float("nan")
                print(f"{desc}; {done}/{total}, {rate}, ETA {eta:.0f} s", file=sys.stderr, flush=True)


class LossProgress:
    """Callable progress(step, total, loss, val_loss) for training; use as a context manager."""

    def __init__(self, label: str, start: int, total: int) -> None:
        self.console = Console(stderr=True)
        self.live = self.console.is_terminal
        self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TextColumn("ETA"),
                             TimeRemainingColumn(), console=self.console, disable=not self.live)
        self._task = self._bar.add_task(label, total=total, completed=start, info="")
        self.label, self.start, self._t0 = label, start, time.perf_counter()
        self._last_logged = start

    def __enter__(self) -> "LossProgress":
        self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        self._bar.stop()

    def __call__(self, step: int, total: int, loss: float, val_loss: float | None) -> None:
        rate = (step - self.start) / max(time.perf_counter() - self._t0, 1e-9)
        val = f"{val_loss:.4f}" if val_loss is not None else "-"
        info = f"loss {loss:.4f}  val {val}  {rate:.2f} steps/s"
        self._bar.update(self._task, completed=step, info=info)
        if not self.live and (step - self._last_logged >= max(total // 50, 1) or step == total):
            self._last_logged = step
            eta = (total - step) / rate if rate > 0 else float("nan")
            print(f"{self.label}: step {step}/{total}, {info}, ETA {eta:.0f} s", file=sys.stderr, flush=True)


class StepsProgress:
    """Callable progress(done, total) for runs of equal chunks of work; use as a context manager."""

    def __init__(self, label: str, unit: str = "chunks") -> None:
        self.console = Console(stderr=True)
        self.live = self.console.is_terminal
        self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
                             TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=self.console,
                             disable=not self.live)
        self.label, self._task, self._last_logged = label, None, -1

    def __enter__(self) -> "StepsProgress":
        self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        self._bar.stop()

    def __call__(self, done: int, total: int) -> None:
        if self._task is None:
            self._task = self._bar.add_task(self.label, total=total)
        self._bar.update(self._task, completed=done, total=total)
        decile = done * 10 // max(total, 1)
        if not self.live and (decile != self._last_logged or done == total):
            self._last_logged = decile
            print(f"{self.label}: {done}/{total}", file=sys.stderr, flush=True)
