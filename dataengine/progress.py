"""Long work as the user sees it: progress bars with rate and ETA, and a Ctrl-C that stops cleanly."""
from __future__ import annotations

import logging
import signal
import threading

from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TaskProgressColumn,
                           TextColumn, TimeElapsedColumn, TimeRemainingColumn)
from rich.text import Text


class RateColumn(ProgressColumn):
    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("-- " + self.unit + "/s" if speed is None else f"{speed:.2f} {self.unit}/s")


def progress_bar(unit: str, enabled: bool = True) -> Progress:
    """A bar that shows done/total, percent, rate in `unit`/s, elapsed time and ETA."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
                    RateColumn(unit), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                    disable=not enabled)


class GracefulInterrupt:
    """Within `with GracefulInterrupt("closing the shards") as stop:`, the first Ctrl-C only sets
    `stop.asked`, so the work can finish what is in hand and save it; a second one raises
    KeyboardInterrupt at once. Outside the main thread (where signals cannot be caught) it never
    asks. Child processes should ignore SIGINT (`ignore_interrupts`) and leave it to the parent."""

    def __init__(self, doing: str, at_once: str = "stop at once"):
        self.doing, self.at_once = doing, at_once
        self.asked = False
        self._old = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True
        logging.getLogger("gesdata").warning(f"interrupted: {self.doing} (Ctrl-C again to {self.at_once})")

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def ignore_interrupts(*_) -> None:
    """For worker processes: Ctrl-C in a terminal reaches the whole process group; the parent acts."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
