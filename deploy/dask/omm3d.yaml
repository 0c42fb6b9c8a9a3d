# Dask configuration for omm3d's scheduler and workers: DASK_CONFIG=<this directory> (deploy/compose.yaml mounts
# it at /etc/dask). The tests and bench/bench_cluster.py start their cluster with it too (tests/dask_support.py).
distributed:
  nanny:
    pre-spawn-environ:
      # Dask sets MALLOC_TRIM_THRESHOLD_=65536 for its worker processes by default. That turns off glibc's adaptive
      # mmap threshold, so every large array becomes a fresh mmap: one reprocess of a 35-slice 768x576 stack took
      # 13.7 s with it against 2.7 s without (docs/scale-out.md). null unsets it; an environment variable cannot
      # (Dask lower-cases the key of a DASK_... variable).
      MALLOC_TRIM_THRESHOLD_: null
