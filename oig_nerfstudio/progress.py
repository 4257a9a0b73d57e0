"""Progress of long loops: a rich bar on a terminal, plain lines in a log.

rich's progress bars draw nothing when stdout is not a terminal (``nohup``, Slurm, ``> log``), so
a long step would leave such a log silent. :class:`LoopProgress` takes rich's calls (``add_task``,
``advance``, ``update``, ``start`` / ``stop`` or ``with``). On a terminal it is a
``rich.progress.Progress`` with the given columns. Elsewhere it prints plain lines for each task:
one when it starts, one whenever another :data:`PLAIN_FRACTION` of it is done (at most one per
:data:`PLAIN_MIN_SECONDS`) or :data:`PLAIN_INTERVAL_SECONDS` have passed since its last line, with
the rate and the time left, and one when it ends::

    Association: views: 12/40 views (30%) after 8 s, 1.50 views/s, about 19 s left

:func:`loop_progress` is the one-task form::

    with loop_progress("Association: views", V, unit="views") as advance:
        for v in range(V):
            ...
            advance()

Light on purpose (the standard library and rich), so every layer of the package can use it.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterator, List, Optional

PLAIN_INTERVAL_SECONDS = 30.0
"""Off a terminal, a task prints a line at least this often (when it advances)."""
PLAIN_FRACTION = 0.1
"""Off a terminal, a task prints a line each time another tenth of it is done..."""
PLAIN_MIN_SECONDS = 2.0
"""... but not more often than this (a fast loop prints its start and end lines only)."""


def default_console():
    """nerfstudio's console when nerfstudio is there (its progress and logs share one stream), else a new one."""
    try:
        from nerfstudio.utils.rich_utils import CONSOLE

        return CONSOLE
    except Exception:  # nerfstudio is optional for this module
        from rich.console import Console

        return Console()


def format_duration(seconds: float) -> str:
    """``0.6 s``, ``12 s``, ``3 min 05 s``, ``1 h 02 min``."""
    if seconds < 9.95:
        return f"{max(0.0, seconds):.1f} s"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


@dataclass
class _PlainTask:
    description: str
    total: Optional[float]
    started: float
    last_line: float
    completed: float = 0.0
    bucket: int = 0
    finished: bool = False


class LoopProgress:
    """``rich.progress.Progress`` on a terminal, plain progress lines elsewhere (see the module docstring).

    Args:
        columns: rich columns of the terminal bar (default: description, bar, done/total, elapsed, time left).
        console: where to write (default: nerfstudio's console); "a terminal" is ``console.is_terminal``.
        transient: remove the terminal bar when done (rich's option).
        disable: show nothing at all.
        unit: what is counted ("images", "views"), for the plain lines.
        bar_on_terminal: False shows nothing on a terminal (plain lines elsewhere only), e.g. in a
            background process whose bar would draw over the training's.
        clock: seconds, monotonic (tests pass a fake one).
        interval, fraction, min_seconds: the plain lines' rhythm (see the module constants).
    """

    def __init__(self, *columns: Any, console=None, transient: bool = False, disable: bool = False, unit: str = "",
                 bar_on_terminal: bool = True, clock: Callable[[], float] = time.monotonic,
                 interval: float = PLAIN_INTERVAL_SECONDS, fraction: float = PLAIN_FRACTION,
                 min_seconds: float = PLAIN_MIN_SECONDS):
        self.console = console if console is not None else default_console()
        self.unit = unit
        self.clock = clock
        self.interval, self.fraction, self.min_seconds = float(interval), float(fraction), float(min_seconds)
        self.terminal = bool(self.console.is_terminal)
        self.plain = not disable and not self.terminal
        self._tasks: Dict[int, _PlainTask] = {}
        self._rich = None
        if not disable and self.terminal and bar_on_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            columns = columns or (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                  TimeElapsedColumn(), TimeRemainingColumn())
            self._rich = Progress(*columns, console=self.console, transient=transient)

    # rich's calls ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self._rich is not None:
            self._rich.start()

    def stop(self) -> None:
        if self._rich is not None:
            self._rich.stop()
        for task in self._tasks.values():
            if not task.finished and task.completed > 0:
                self._end(task, stopped=True)

    def __enter__(self) -> "LoopProgress":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def add_task(self, description: str, total: Optional[float] = None, **kwargs) -> int:
        task_id = self._rich.add_task(description, total=total, **kwargs) if self._rich is not None else len(self._tasks)
        if self.plain:
            now = self.clock()
            task = _PlainTask(description, total, now, now)
            self._tasks[task_id] = task
            self._print(f"{description}: 0/{self._count(total)} {self.unit}".rstrip() if total else f"{description}: started")
        return task_id

    def advance(self, task_id: int, advance: float = 1) -> None:
        if self._rich is not None:
            self._rich.advance(task_id, advance)
        task = self._tasks.get(task_id)
        if task is not None:
            task.completed += advance
            self._maybe_print(task)

    def update(self, task_id: int, *, completed: Optional[float] = None, total: Optional[float] = None,
               advance: Optional[float] = None, description: Optional[str] = None, **kwargs) -> None:
        if self._rich is not None:
            self._rich.update(task_id, completed=completed, total=total, advance=advance, description=description,
                              **kwargs)
        task = self._tasks.get(task_id)
        if task is not None:
            if description is not None:
                task.description = description
            if total is not None:
                task.total = total
            if completed is not None:
                task.completed = completed
            if advance is not None:
                task.completed += advance
            self._maybe_print(task)

    # plain lines ----------------------------------------------------------------------------------
    def _count(self, x: Optional[float]) -> str:
        if x is None:
            return "?"
        return str(int(x)) if float(x).is_integer() else f"{x:.1f}"

    def _rate(self, task: _PlainTask, elapsed: float) -> str:
        per = f" {self.unit}/s" if self.unit else "/s"
        return f"{task.completed / elapsed:.2f}{per}" if elapsed > 0 and task.completed > 0 else f"-{per}"

    def _maybe_print(self, task: _PlainTask) -> None:
        if task.finished:
            return
        if task.total and task.completed >= task.total:
            self._end(task)
            return
        now = self.clock()
        bucket = int(math.floor(task.completed / task.total / self.fraction)) if task.total else 0
        due = now - task.last_line >= self.interval
        due |= bucket > task.bucket and now - task.last_line >= self.min_seconds
        if not due:
            return
        task.last_line, task.bucket = now, bucket
        elapsed = now - task.started
        done = f"{self._count(task.completed)}/{self._count(task.total)} {self.unit}".rstrip()
        text = f"{task.description}: {done}"
        if task.total:
            text += f" ({100.0 * task.completed / task.total:.0f}%)"
        text += f" after {format_duration(elapsed)}, {self._rate(task, elapsed)}"
        if task.total and task.completed > 0 and elapsed > 0:
            left = (task.total - task.completed) * elapsed / task.completed
            text += f", about {format_duration(left)} left"
        self._print(text)

    def _end(self, task: _PlainTask, stopped: bool = False) -> None:
        task.finished = True
        elapsed = self.clock() - task.started
        done = f"{self._count(task.completed)}/{self._count(task.total)} {self.unit}".rstrip()
        how = "stopped at" if stopped else "done,"
        self._print(f"{task.description}: {how} {done} in {format_duration(elapsed)} ({self._rate(task, elapsed)})")

    def _print(self, text: str) -> None:
        self.console.print(text, markup=False, highlight=False, soft_wrap=True)


@contextmanager
def loop_progress(description: str, total: int, enabled: bool = True, unit: str = "", console=None,
                  transient: bool = True, bar_on_terminal: bool = True, columns: Optional[List[Any]] = None,
                  **kwargs) -> Iterator[Callable[..., None]]:
    """One task of :class:`LoopProgress`; yields ``advance(n=1)``. ``enabled=False`` shows nothing."""
    with LoopProgress(*(columns or ()), console=console, transient=transient, disable=not enabled, unit=unit,
                      bar_on_terminal=bar_on_terminal, **kwargs) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n=1: bar.advance(task, n)


__all__ = ["LoopProgress", "PLAIN_FRACTION", "PLAIN_INTERVAL_SECONDS", "PLAIN_MIN_SECONDS", "default_console",
           "format_duration", "loop_progress"]
