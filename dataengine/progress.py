"""Long work as the user sees it: progress bars with rate and ETA, and a Ctrl-C that stops cleanly."""
from __future__ import annotations

import ctypes
import logging
import os
import signal
import threading
import time
from datetime import timedelta

from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TaskProgressColumn,
                           TextColumn, TimeElapsedColumn)
from rich.console import Console
from rich.text import Text


def mean_rate(task) -> float | None:
    """Units per second since the task started, counting only the work done in this run (a
    resumed task is added with `resumed_from=` what was already done). Work that arrives in
    bursts (a whole scene block of samples at once) makes rich's own windowed speed swing between
    zero and many times the true rate; the mean over the run does not."""
    elapsed = task.finished_time if task.finished else task.elapsed   # rich's elapsed runs on after the end
    done = task.completed - task.fields.get("resumed_from", 0)
    if not elapsed or done <= 0:
        return None
    return done / elapsed


class RateColumn(ProgressColumn):
    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        rate = mean_rate(task)
        return Text("-- " + self.unit + "/s" if rate is None else f"{rate:.2f} {self.unit}/s")


class RemainingColumn(ProgressColumn):
    """ETA at the mean rate (`mean_rate`)."""

    def render(self, task) -> Text:
        rate = mean_rate(task)
        if task.finished:
            return Text("0:00:00")
        if rate is None or task.total is None:
            return Text("-:--:--")
        return Text(str(timedelta(seconds=int(round((task.total - task.completed) / rate)))))


# Seconds between the progress lines written where stderr is no terminal (a log file, a batch job).
LOG_EVERY_S = 30.0


class _Progress(Progress):
    """rich's Progress on stderr. Where stderr is no terminal, rich draws nothing until the end and
    then one bar (it went to stdout, into the report); instead a plain line per task is logged every
    LOG_EVERY_S seconds and at the end: "samples: 120/16000 (0.8 %), 5.80 samples/s, elapsed
    0:00:21, ETA 0:45:37"."""

    def __init__(self, *columns, unit: str, enabled: bool):
        console = Console(stderr=True)
        self._plain = enabled and not console.is_terminal
        self._unit = unit
        self._logged = time.monotonic()
        super().__init__(*columns, console=console, disable=not enabled or self._plain)

    def update(self, task_id, **kwargs) -> None:
        super().update(task_id, **kwargs)
        self._log()

    def advance(self, task_id, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._log()

    def stop(self) -> None:
        super().stop()
        self._log(at_end=True)

    def _log(self, at_end: bool = False) -> None:
        if not self._plain or not (at_end or time.monotonic() - self._logged >= LOG_EVERY_S):
            return
        self._logged = time.monotonic()
        for task in self.tasks:
            if task.total is None:
                continue
            rate = mean_rate(task)
            eta = RemainingColumn().render(task).plain
            self.console.print(f"{task.description}: {int(task.completed)}/{int(task.total)} "
                               f"({100 * task.completed / max(task.total, 1):.1f} %), "
                               + ("-- " if rate is None else f"{rate:.2f} ") + f"{self._unit}/s, elapsed "
                               f"{timedelta(seconds=int(task.finished_time or task.elapsed or 0))}, ETA {eta}",
                               highlight=False, soft_wrap=True)


def progress_bar(unit: str, enabled: bool = True) -> Progress:
    """A bar that shows done/total, percent, rate in `unit`/s, elapsed time and ETA (on stderr;
    plain lines every LOG_EVERY_S seconds where stderr is no terminal)."""
    return _Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
                     RateColumn(unit), TimeElapsedColumn(), TextColumn("ETA"), RemainingColumn(),
                     unit=unit, enabled=enabled)


class GracefulInterrupt:
    """Within `with GracefulInterrupt("closing the shards") as stop:`, the first Ctrl-C (SIGINT) or
    SIGTERM (`kill`, `timeout`, a batch scheduler's stop) only sets `stop.asked`, so the work can
    finish what is in hand and save it; a second one raises KeyboardInterrupt at once. Outside the
    main thread (where signals cannot be caught) it never asks. Child processes should ignore SIGINT
    (`ignore_interrupts`) and leave it to the parent."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, doing: str, at_once: str = "stop at once", shared=None):
        """`shared`: a multiprocessing value set to 1 when a stop is asked, for workers that
        `ignore_interrupts(stopping=shared)`."""
        self.doing, self.at_once = doing, at_once
        self.asked = False
        self.shared = shared
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def _handle(self, signum, frame):
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True
        if self.shared is not None:
            self.shared.value = 1
        if signum == signal.SIGINT:
            what, again = "interrupted", "Ctrl-C again"
        else:
            what, again = f"stopped by {signal.Signals(signum).name}", "a second signal or Ctrl-C"
        logging.getLogger("gesdata").warning(f"{what}: {self.doing} ({again} to {self.at_once})")

    def __exit__(self, *exc):
        for s, old in self._old.items():
            signal.signal(s, old)
        return False


PR_SET_PDEATHSIG = 1   # linux/prctl.h


# How long a worker's SIGTERM waits to learn whether its parent stops on the same signal (seconds).
# The parent's handler runs between its bytecodes: after a C call in hand (a backward pass, a
# CUDA sync) that may take seconds.
STOP_WAIT_S = 5.0


def ignore_interrupts(*_, stopping=None) -> None:
    """For worker processes: Ctrl-C in a terminal reaches the whole process group; the parent acts,
    and ends the workers when they have left the job in hand. SIGTERM keeps its default (a pool
    ends its other workers with it when one dies), except with `stopping`, the shared value the
    parent's GracefulInterrupt sets: `timeout` and batch schedulers send SIGTERM to the whole
    group too, and a worker that died of it broke the parent's stop (a trainer's data workers: a
    traceback and no checkpoint). Such a SIGTERM, which comes as the parent stops, is ignored like
    Ctrl-C; one that comes alone still ends the worker, STOP_WAIT_S later. On Linux a worker is
    also killed when its parent ends, however it ends (kill -9, the OOM killer): it would otherwise
    run on as an orphan, holding its memory (about 550 MB for a generate worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if stopping is not None:
        signal.signal(signal.SIGTERM, lambda signum, frame: _term_unless_stopping(stopping))
    import multiprocessing
    parent = multiprocessing.parent_process()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            return
    except (OSError, AttributeError, TypeError):   # not Linux: the worker ends when its pipe to the pool closes
        return
    if parent is not None and os.getppid() != parent.pid:   # the parent ended before the request took hold
        os._exit(1)


def _term_unless_stopping(stopping) -> None:
    deadline = time.monotonic() + STOP_WAIT_S
    while not stopping.value:     # the parent's handler may run a moment after this one
        if time.monotonic() > deadline:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        time.sleep(0.01)
