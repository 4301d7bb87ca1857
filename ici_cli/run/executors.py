"""Executors behind one interface: ``executor(tasks, workers=..., scheduler=...)`` yields each task's record as
it completes. A task is (pipeline, capture, workspace, force); the record is ``process_capture``'s.

* ``serial``: in this process, one capture after the other (the matcher still uses both cores);
* ``process``: a pool of worker processes, each pinned to one thread (OpenCV, BLAS/OpenMP and our own two
  cost threads), so N workers use N cores without oversubscription;
* ``dask``: Dask distributed (``pip install -e '.[dask]'``): an existing scheduler (address or scheduler
  file) or a local cluster of N single-threaded worker processes. Workers need the same ``ici`` and must
  see the captures and the workspace at the same paths (a shared file system). A capture longer than one of
  the matcher's strips has its strips matched as tasks of the cluster, on every worker.

Every worker writes its outputs atomically and returns paths; only the parent prints.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator

from ici_cli.errors import InputError
from ici_cli.threads import THREAD_VARIABLES, keep_freed_memory, pin_one_thread

EXECUTORS: dict[str, Callable[..., Iterator[dict]]] = {}


def register(name: str):
    def decorate(function):
        EXECUTORS[name] = function
        return function

    return decorate


def _run(task) -> dict:
    from ici_cli.run import process_capture

    # a Dask worker's process was not started by ici: its nanny sets MALLOC_TRIM_THRESHOLD_=65536, under which
    # glibc hands every freed array back and ici runs about 2× slower; this overrides it (also on late joiners)
    keep_freed_memory()
    pipeline, capture, workspace, force = task
    return process_capture(pipeline, capture, workspace, force=force)


#: a strip of a long capture goes before the captures still waiting: the worker whose capture waits for its
#: strips takes them first, instead of starting (and holding in memory) one more capture
STRIP_PRIORITY = 10


def _run_on_cluster(task) -> dict:
    """A capture in a Dask worker: the strips of its match (a capture longer than one strip) become tasks of the
    cluster, so that one long capture is matched on every worker and stitched here, the same maps bit for bit as
    in one process."""
    from ici_cli.match.numpy_backend import strips_run_by

    def on_the_cluster(function, tasks):
        import warnings
        from collections import deque

        from distributed import get_client, rejoin, secede

        client = get_client()
        # each strip goes with its part of the images (about 10 MB for 2500 triggers × 9 views × 421 px) inside
        # its task, through the scheduler: scattered to this worker instead, the data had to be served by this
        # worker's event loop while its thread matched strips and held the GIL, and two workers took 13.0–14.1 s
        # instead of 11.4–13.2 s at 20 000 triggers. A few strips per worker are in flight at a time, so that
        # the scheduler holds a few strips' data, not a whole capture's
        window = 2 * max(1, len(client.scheduler_info()["workers"]))
        pending = iter(tasks)  # each strip's images are cut as it is taken
        futures: deque = deque()

        def submit_more():
            with warnings.catch_warnings():  # Dask's advice against large graphs: measured above
                warnings.filterwarnings("ignore", message="Sending large graph")
                while len(futures) < window and (task := next(pending, None)) is not None:
                    futures.append(client.submit(function, task, pure=False, priority=STRIP_PRIORITY))

        submit_more()
        secede()  # while this capture waits, its worker's thread takes strips too (its own or another's)
        try:
            while futures:
                future = futures.popleft()
                result = future.result()
                future.release()
                submit_more()
                yield result
        finally:
            rejoin()

    with strips_run_by(on_the_cluster):
        return _run(task)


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


#: what a worker of the local cluster imports before its first capture: imported once, in the fork server
WORKER_MODULES = ("numpy", "cv2", "ici_cli.run", "ici_cli.match.numpy_backend", "distributed")


def _start_fork_server(environment: dict[str, str | None]) -> bool:
    """Start this process's multiprocessing fork server now, in ``environment``, importing WORKER_MODULES.

    The local cluster's workers are then forked from it: each starts in ~0.05 s with everything imported, instead
    of a spawned interpreter that imports Dask distributed and NumPy again (0.9–1.4 s here, the two workers at
    once). Started before this process imports Dask, the server's imports run on the other core meanwhile. The
    server is a fresh interpreter with no event loop or threads of its own (OpenBLAS pinned to one thread before
    NumPy is imported): what makes forking it safe where forking this process would not be. Returns False
    where the platform has no fork server (the workers are spawned there)."""
    import multiprocessing
    import multiprocessing.forkserver

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return False
    def put(values):
        for name, value in values.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value

    # only the variables it sets are put back: this process's environment is never emptied, even for a moment
    saved = {name: os.environ.get(name) for name in environment}
    put(environment)
    try:
        multiprocessing.set_forkserver_preload(list(WORKER_MODULES))
        multiprocessing.forkserver.ensure_running()
    finally:
        put(saved)
    return True


def _dask_client(workers: int, scheduler: str | None):
    import importlib.util

    if importlib.util.find_spec("distributed") is None:
        raise InputError("the dask executor needs Dask distributed: in the project's checkout run "
                         "`.venv/bin/pip install -e '.[dask]'` (or pip install 'dask[distributed]')")
    # the environment pins BLAS/OpenMP before the worker process imports NumPy (too late from client.run). Dask's
    # nanny also sets MALLOC_TRIM_THRESHOLD_=65536 in its workers: glibc then hands every freed array back to the
    # system and maps the next one afresh, and touching fresh pages is what this machine is slow at: a capture took
    # 1.3 s in a Dask worker against 0.7 s in a pool worker. Without it the two are the same.
    environment: dict[str, str | None] = {name: "1" for name in (*THREAD_VARIABLES, "ICI_THREADS")}
    environment["MALLOC_TRIM_THRESHOLD_"] = None
    forked = scheduler is None and _start_fork_server(environment)
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler:
        if os.path.isfile(scheduler):
            return Client(scheduler_file=scheduler), None
        return Client(scheduler), None
    # forked workers keep the fork server's environment; spawned ones get it from the nanny's pre-spawn environment
    # (LocalCluster's env= did not reach the workers' environment here). Dask's sampling profiler (a thread that
    # takes the GIL every 10 ms) is off too: nobody reads it here.
    settings = {f"distributed.nanny.pre-spawn-environ.{name}": value for name, value in environment.items()}
    settings["distributed.worker.profile.enabled"] = False
    if forked:
        import distributed.utils

        settings["distributed.worker.multiprocessing-method"] = "forkserver"
        # Dask would otherwise import every optional package it knows of (pandas among them) in this process to
        # preload them in a fork server it believes it starts; the server already runs
        distributed.utils._forkserver_preload_set = True
    # the cluster's own housekeeping runs on the two cores the captures need, and the scheduler and nannies run
    # in this process: the event loops' health check every 20 ms, the dashboard's system monitor every 0.5 s,
    # the memory monitors every 0.1 s and work stealing every 0.1 s. At 1–10 s each (nobody watches a
    # dashboard here; a capture's memory grows over seconds, not milliseconds) this process used 0.55–0.6 s of
    # CPU instead of 0.7–1.0 s over 20 captures, and the run took 5.5–6.7 s instead of 6.0–7.2 s (process pool:
    # 5.0–6.2 s) in runs taken in turn
    settings.update({"distributed.admin.tick.interval": "1s", "distributed.admin.system-monitor.interval": "10s",
                     "distributed.worker.memory.monitor-interval": "1s",
                     "distributed.scheduler.work-stealing-interval": "1s"})
    with dask.config.set(settings):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=50)
    return Client(cluster), cluster


@register("dask")
def dask(tasks, *, workers: int = 2, scheduler: str | None = None) -> Iterator[dict]:
    client, cluster = _dask_client(workers, scheduler)  # first: it starts the workers' imports before its own
    from dask.distributed import as_completed

    try:
        client.run(pin_one_thread)
        futures = [client.submit(_run_on_cluster, task, pure=False) for task in tasks]
        for future in as_completed(futures):
            yield future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
