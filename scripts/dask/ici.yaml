# Dask settings for workers that run ici (point DASK_CONFIG at this folder before `dask worker`).
# Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its workers: glibc then returns every freed array to the
# system and maps the next one afresh, which made ici's steps 1.8x slower per capture (docs/operations.md).
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null
  worker:
    profile:
      enabled: false   # the sampling profiler takes the GIL every 10 ms; nobody reads it here
    memory:
      monitor-interval: 1s   # 100 ms by default; a capture's memory grows over seconds
  admin:
    tick:
      interval: 1s     # the event loop's health check, 20 ms by default
    system-monitor:
      interval: 10s    # feeds the dashboard only
