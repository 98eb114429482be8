"""Progress on stderr, one style for every command: the house bar (:func:`bar`) and
:class:`Reporter`, which shows the ``progress(stage, done, total)`` callbacks of model code
(model.progress) and of flows/services.py.

On a terminal a reporter draws a live bar per stage (done/total, elapsed, ETA), with its
notes (a training's epoch lines) printed above it; anywhere else (a pipe, a CI log,
tests) it prints plain lines: a stage's progress every 10 % (a second apart at least),
its end, and every note, with no escape codes. Results go to stdout, so ``--json`` stays
parseable whatever is reported.
"""

from __future__ import annotations

import time
from collections.abc import Callable


def bar(
    label: str,
    quiet: bool,
    *columns,
    remaining: bool = False,
    auto_refresh: bool = True,
    redirect_stdout: bool = True,
):
    """The house progress bar on stderr: label, bar, done/total, ``columns``, elapsed
    (a rich Progress; ``label`` may name the task's fields: ``{task.description}``)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn(label, style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        *(TextColumn(c, markup=False) if isinstance(c, str) else c for c in columns),
        TimeElapsedColumn(),
        *([TimeRemainingColumn()] if remaining else []),
        console=Console(stderr=True),
        auto_refresh=auto_refresh,
        redirect_stdout=redirect_stdout,
        disable=quiet,
    )


def hms(seconds: float) -> str:
    """``h:mm:ss``."""
    s = max(0, round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class _Stage:
    def __init__(self, name: str, total: int, start: float) -> None:
        self.name, self.total, self.start = name, total, start
        self.done = 0
        self.shown = 0  # the last tenth printed
        self.shown_at = start
        self.ended = False
        self.task = None  # its row of the live bar

    def eta(self, now: float) -> str:
        if self.done <= 0:
            return "ETA ?"
        return f"ETA {hms((now - self.start) / self.done * (self.total - self.done))}"


class Reporter:
    """``progress(stage, done, total)`` shown on stderr, prefixed by ``label`` (the
    command): a live bar on a terminal, else plain lines (see the module's docstring);
    ``write`` given (a logger's ``info``), plain lines to it instead; ``quiet``: nothing.
    A stage's clock starts where the one before it ended (or where the reporter started).
    :meth:`note` adds a line to the next report (printed above the bar on a terminal).
    Use it as a context manager: the bar is drawn inside the block."""

    def __init__(
        self,
        label: str,
        quiet: bool = False,
        write: Callable[[str], None] | None = None,
        every: float = 0.1,
        min_interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.label = label
        self.quiet = quiet
        self.every = every
        self.min_interval_s = min_interval_s
        self._clock = clock
        self._write = write
        self._console = None
        self._bar = None
        self._stage: _Stage | None = None
        self._mark = clock()
        self._note: str | None = None
        if write is None and not quiet:
            from rich.console import Console

            self._console = Console(stderr=True, highlight=False, soft_wrap=True)

    @property
    def live(self) -> bool:
        """Whether a bar is drawn (stderr is a terminal that understands escape codes)."""
        c = self._console
        return c is not None and c.is_terminal and not c.is_dumb_terminal

    def __enter__(self) -> Reporter:
        if self.live:
            self._bar = bar(
                "{task.description}", False, "{task.fields[eta]}", redirect_stdout=False
            )
            self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._note is not None and exc[0] is None:
            self._print(self._note)
            self._note = None
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def note(self, text: str) -> None:
        """A line for the next report (an epoch's metrics), after its stage and count."""
        if not self.quiet:
            self._note = text

    def __call__(self, stage: str, done: int, total: int, note: str | None = None) -> None:
        if self.quiet or total <= 0:
            return
        if note is not None:
            self.note(note)
        now = self._clock()
        s = self._stage
        if s is None or s.name != stage or s.total != total or done < s.done:
            start = now if done == 0 else self._mark
            s = self._stage = _Stage(stage, total, start)
            if self._bar is not None:
                s.task = self._bar.add_task(self._title(stage), total=total, eta="")
        s.done = min(done, total)
        self._mark = now
        if self._bar is not None:
            eta = "" if s.done >= total else s.eta(now)
            self._bar.update(s.task, completed=s.done, eta=eta)
            if self._note is not None:
                self._print(f"{self._title(s.name)} {s.done}/{s.total}  {self._note}")
                self._note = None
            return
        tenth = int(s.done / total / self.every)
        due = (
            self._note is not None
            or (s.done >= total and not s.ended)
            or (tenth > s.shown and s.done > 0 and now - s.shown_at >= self.min_interval_s)
        )
        if s.done >= total:
            s.ended = True
        if due:
            s.shown, s.shown_at = max(tenth, s.shown), now
            self._print(self._line(s, now))

    def _title(self, stage: str) -> str:
        return f"{self.label}: {stage}"

    def _line(self, s: _Stage, now: float) -> str:
        elapsed = hms(now - s.start)
        if s.done >= s.total:
            text = f"{self._title(s.name)} {s.done}/{s.total} ({elapsed})"
        else:
            pct = 100 * s.done // s.total
            text = f"{self._title(s.name)} {s.done}/{s.total} ({pct} %, {elapsed}, {s.eta(now)})"
        if self._note is not None:
            text, self._note = f"{text}  {self._note}", None
        return text

    def _print(self, text: str) -> None:
        if self._write is not None:
            self._write(text)
        elif self._bar is not None:
            self._bar.console.print(text, markup=False, highlight=False, soft_wrap=True)
        else:
            self._console.print(text, markup=False, highlight=False, soft_wrap=True)
