"""One-thread environments for OpenMP/BLAS, importable before numpy (no heavy imports)."""

from __future__ import annotations

import os
from contextlib import contextmanager

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def one_thread_env():
    """Set the thread variables to 1 (read by libraries loaded later) and restore them after."""
    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    os.environ.update({v: "1" for v in THREAD_VARS})
    try:
        yield
    finally:
        for v, val in saved.items():
            if val is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = val


_BLAS = None


@contextmanager
def blas_one_thread():
    """One thread for numpy's BLAS (OpenBLAS, MKL) inside the block: the same float summation
    order on every machine, and no thread hand-offs for the small products a codec makes, which
    cost more than the products themselves when other processes share the cores. The library
    scan runs once per process (threadpoolctl's ``threadpool_limits`` repeats it, ~1 ms)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    with _BLAS.limit(limits=1, user_api="blas"):
        yield
