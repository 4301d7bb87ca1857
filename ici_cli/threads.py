"""How many threads a step may use on this machine."""

from __future__ import annotations

import os


def worker_threads() -> int:
    """Threads for the cost loops, the refinement and file compression: 2 (this machine's cores), 1 in a batch
    worker pinned by ``ICI_THREADS=1`` (`ici run --executor process|dask` runs one capture per core instead)."""
    return 1 if os.environ.get("ICI_THREADS") == "1" else 2
