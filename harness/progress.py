"""Progress over a known number of steps: a rich bar on a terminal, plain timestamped lines in a log."""
from __future__ import annotations

import sys
import time


def stamp() -> str:
    """UTC wall clock for log lines."""
    return time.strftime("%H:%M:%S", time.gmtime())


class Steps:
    """``with Steps(enabled, total, title) as step: step("doing x")`` — each call
    after the first advances the bar by one and shows its description. When stderr is not a
    terminal (a nightly's log file, CI), each step is one line instead:
    ``[12:03:07] bench 12/300 (41 s) landmarks.onnx.fp32 onnxruntime t=1 [1/3]``."""

    def __init__(self, enabled: bool, total: int, title: str, stream=None):
        self.enabled, self.total, self.title = enabled, total, title
        self.stream = stream if stream is not None else sys.stderr
        self._bar = None

    def __enter__(self):
        if not self.enabled:
            return lambda _msg: None
        if not getattr(self.stream, "isatty", lambda: False)():
            return self._lines()
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
        self._bar = Progress(TextColumn("[bold]{task.fields[title]}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TextColumn("{task.description}"), transient=True)
        self._bar.start()
        task = self._bar.add_task("", total=self.total, title=self.title)
        started = [False]

        def step(msg: str) -> None:
            if started[0]:
                self._bar.advance(task)
            started[0] = True
            self._bar.update(task, description=msg)
        return step

    def _lines(self):
        t0, n = time.perf_counter(), [0]

        def step(msg: str) -> None:
            n[0] += 1
            print(f"[{stamp()}] {self.title} {n[0]}/{self.total} ({time.perf_counter() - t0:.0f} s) {msg}",
                  file=self.stream, flush=True)
        return step

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.stop()
        return False
