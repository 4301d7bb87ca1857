"""How many threads a step may use on this machine."""

from __future__ import annotations

import os

#: the variables that size BLAS's and OpenMP's thread pools
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def worker_threads() -> int:
    """Threads for the cost loops, the refinement and file compression: 2 (this machine's cores), 1 in a batch
    worker pinned by ``ICI_THREADS=1`` (`ici run --executor process|dask` runs one capture per core instead)."""
    return 1 if os.environ.get("ICI_THREADS") == "1" else 2


def keep_freed_memory(*, large_arrays: bool = False) -> bool:
    """Ask glibc to keep freed memory for reuse instead of handing it back to the system.

    The matcher frees and allocates arrays of tens of MB per strip and per tile. By default glibc maps arrays
    above its threshold (128 kB, growing to at most 32 MB) afresh and trims the heap's freed top, so each one
    is faulted in page by page again; on this kind of virtual machine that first touch costs more than the
    arithmetic (one process's match of 20 000 triggers: 15.3 s with glibc's defaults, 13.0 s without them).
    The thresholds raised here keep the pages: a worker's memory stays at its peak, which the memory budget
    already counts. Returns False where the C library is not glibc (nothing to do there).

    ``large_arrays``: arrays above glibc's largest threshold (32 MB) from the heap too, never mapped afresh: for a
    process that allocates the same large arrays task after task (a strip worker: its SGM sums are 39 MB per
    5000 triggers). Not for a command that allocates its arrays once: mapped afresh, they get the huge pages
    NumPy asks for, and an export of 20 000 triggers took 5.2-6.6 s from the heap against 2.9-3.0 s mapped.
    """
    import ctypes

    try:  # glibc's soname directly: ctypes.util.find_library runs ldconfig, 20 ms of every command's start-up
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -3, -4
    # glibc's largest mmap threshold (4 MiB · sizeof(long)); the trim threshold has no such limit
    kept = bool(mallopt(M_MMAP_THRESHOLD, 32 << 20)) and bool(mallopt(M_TRIM_THRESHOLD, 1 << 30))
    return kept and (not large_arrays or bool(mallopt(M_MMAP_MAX, 0)))


def pin_one_thread() -> None:
    """Make this process use one core (BLAS/OpenMP, OpenCV and ici's own threads) and keep its freed memory:
    the set-up of a worker process that runs beside others, one per core."""
    for variable in THREAD_VARIABLES:
        os.environ[variable] = "1"
    os.environ["ICI_THREADS"] = "1"
    keep_freed_memory()
    import cv2

    cv2.setNumThreads(1)
