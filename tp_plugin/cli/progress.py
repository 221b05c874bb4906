"""Progress on stderr for long CLI work (tqdm): a frame counter, or an elapsed-time line for steps without counts.

Shown only when stderr is a terminal (never in pipes, logs or tests that capture it) and not
turned off by the command's --quiet; nothing appears for work that ends within DELAY_S seconds, and
the line is cleared when the work ends, so the command's own output follows as before.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

DELAY_S = 2.0
"""Seconds of work before a progress line appears."""
TICK_S = 0.5
"""Seconds between redraws of an elapsed-time line."""
REDRAW_S = 0.1
"""Least seconds between redraws of a bar (tqdm's mininterval): updates in between are counted, not drawn."""


def wanted(quiet: bool = False) -> bool:
    """Whether to draw progress: stderr is a terminal and the user did not ask for quiet."""
    if quiet:
        return False
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError, OSError):  # no stderr, a closed one, or a stand-in without isatty
        return False


def _bar(desc: str, enabled: bool, **kwargs: Any) -> Any:
    from tqdm import tqdm

    return tqdm(desc=desc, disable=not enabled, file=sys.stderr, dynamic_ncols=True, leave=False,
                delay=DELAY_S, mininterval=REDRAW_S, **kwargs)


@contextmanager
def counting(total: int, desc: str, unit: str = "frame", quiet: bool = False) -> Iterator[Callable[[int], None]]:
    """A bar of `total` units; the block calls the yielded `done(n)` with the number of units finished so far."""
    bar = _bar(desc, wanted(quiet), total=total, unit=unit)

    def done(n: int) -> None:
        bar.update(max(0, n - bar.n))

    try:
        yield done
    finally:
        bar.close()


@contextmanager
def elapsed(desc: str, quiet: bool = False) -> Iterator[None]:
    """`desc [mm:ss]`, redrawn every TICK_S seconds while the block runs (work that reports no steps)."""
    enabled = wanted(quiet)
    if not enabled:
        yield
        return
    bar = _bar(desc, enabled, total=None, bar_format="{desc} [{elapsed}]")
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(TICK_S):
            bar.update(0)  # redraws once DELAY_S has passed (and records that it did, so close() clears it)

    thread = threading.Thread(target=tick, name="tp-progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        bar.close()
