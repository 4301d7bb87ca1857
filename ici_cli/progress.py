"""Progress bars on stderr for the long loops (views of a capture, tiles of the refinement, rows rendered).

The core only wraps its loops in :func:`steps`; whether a bar shows is the command line's decision
(:func:`enable`: on for a terminal, off under ``-q`` or ``--json``), and tqdm itself stays silent when stderr is
not a terminal, so pipelines, cron jobs and tests see nothing.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable

_enabled = False


def enable(on: bool) -> None:
    """Show progress bars (when stderr is a terminal) from now on, or never."""
    global _enabled
    _enabled = bool(on)


def steps(iterable: Iterable, *, what: str, unit: str, total: int | None = None) -> Iterable:
    """``iterable`` itself, or wrapped in a bar ``what`` counting ``unit``s that disappears when done."""
    if not _enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=what, unit=unit, file=sys.stderr, leave=False, disable=None,
                dynamic_ncols=True)


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def bar(total: int, *, what: str, unit: str):
    """A bar to ``update()`` by hand (stages of different work), or one that shows nothing; ``close()`` when done."""
    if not _enabled:
        return _Silent()
    from tqdm import tqdm

    return tqdm(total=total, desc=what, unit=unit, file=sys.stderr, leave=False, disable=None, dynamic_ncols=True)
