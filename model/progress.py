"""How far long model code is, as a plain callback: ``progress(stage, done, total)``.

Model code that takes long (training, the outage evaluation, the ONNX export and its
checks) takes an optional ``progress`` and calls it with the stage it is in (``"epoch"``,
``"30 s outages, dvse streamed: window"``: what ``done`` counts reads last), how many
units of it are done (0 as the stage starts, ``total`` as it ends, never backwards) and
how many it has. Stages follow one another; what shows them is the caller's: the CLI
draws a bar on a terminal and prints plain lines elsewhere (flows/cli/progress.py), a
Prefect flow or a service passes none (nothing is reported). No rendering here.

Code of one stage (a loop over batches, over seconds) takes a ``(done, total)``
callback instead: :func:`bound` makes one of a ``progress``.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[str, int, int], None]
Count = Callable[[int, int], None]


def bound(progress: Progress | None, stage: str) -> Count | None:
    """``progress`` of the one stage ``stage``, as a ``(done, total)`` callback (``None``
    without a ``progress``)."""
    if progress is None:
        return None
    return lambda done, total: progress(stage, done, total)
