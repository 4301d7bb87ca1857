"""Executors behind one interface: ``executor(tasks, workers=..., scheduler=...)`` yields each task's record as
it completes. A task is (pipeline, capture, workspace, force); the record is ``process_capture``'s.

* ``serial``: in this process, one capture after the other (the matcher still uses both cores);
* ``process``: a pool of worker processes, each pinned to one thread (OpenCV, BLAS/OpenMP and our own two
  cost threads), so N workers use N cores without oversubscription;
* ``dask``: Dask distributed (``pip install 'ici-cli[dask]'``): an existing scheduler (address or scheduler
  file) or a local cluster of N single-threaded worker processes. Workers need the same ``ici`` and must
  see the captures and the workspace at the same paths (a shared file system).

Every worker writes its outputs atomically and returns paths; only the parent prints.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator

from ici_cli.errors import InputError

EXECUTORS: dict[str, Callable[..., Iterator[dict]]] = {}

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def register(name: str):
    def decorate(function):
        EXECUTORS[name] = function
        return function

    return decorate


def pin_one_thread() -> None:
    """Make this process use one core: BLAS/OpenMP, OpenCV and ici's own cost threads."""
    for variable in _THREAD_VARIABLES:
        os.environ[variable] = "1"
    os.environ["ICI_THREADS"] = "1"
    import cv2

    cv2.setNumThreads(1)


def _run(task) -> dict:
    from ici_cli.run import process_capture

    pipeline, capture, workspace, force = task
    return process_capture(pipeline, capture, workspace, force=force)


@register("serial")
def serial(tasks, *, workers: int = 1, scheduler: str | None = None) -> Iterator[dict]:
    for task in tasks:
        yield _run(task)


@register("process")
def process(tasks, *, workers: int = 2, scheduler: str | None = None) -> Iterator[dict]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a fresh interpreter per worker, pinned before NumPy or OpenCV start their thread pools
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=pin_one_thread) as pool:
        futures = [pool.submit(_run, task) for task in tasks]
        for future in as_completed(futures):
            yield future.result()


def _dask_client(workers: int, scheduler: str | None):
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("the dask executor needs Dask distributed: pip install 'ici-cli[dask]'") from None
    if scheduler:
        if os.path.isfile(scheduler):
            return Client(scheduler_file=scheduler), None
        return Client(scheduler), None
    # the environment pins BLAS/OpenMP before the worker process imports NumPy (too late from client.run)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=50, env={**dict.fromkeys(_THREAD_VARIABLES, "1"), "ICI_THREADS": "1"})
    return Client(cluster), cluster


@register("dask")
def dask(tasks, *, workers: int = 2, scheduler: str | None = None) -> Iterator[dict]:
    from dask.distributed import as_completed

    client, cluster = _dask_client(workers, scheduler)
    try:
        client.run(pin_one_thread)
        futures = [client.submit(_run, task, pure=False) for task in tasks]
        for future in as_completed(futures):
            yield future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
