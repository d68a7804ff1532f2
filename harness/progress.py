"""A rich progress bar over a known number of steps, or nothing."""
from __future__ import annotations


class Steps:
    """``with Steps(enabled, total, title) as step: step("doing x")`` — each call
    after the first advances the bar by one and shows its description."""

    def __init__(self, enabled: bool, total: int, title: str):
        self.enabled, self.total, self.title = enabled, total, title
        self._bar = None

    def __enter__(self):
        if not self.enabled:
            return lambda _msg: None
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

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.stop()
        return False
