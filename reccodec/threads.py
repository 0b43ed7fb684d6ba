"""The one place that limits thread pools: OpenMP/BLAS environment variables, numpy's BLAS
(through threadpoolctl) and torch's intra-op pool. Importable before numpy (no heavy imports
at module level)."""

from __future__ import annotations

import os
import sys
import threading
from contextlib import contextmanager

__all__ = ["THREAD_VARS", "TORCH_SEARCH_THREADS", "one_thread_env", "blas_threads", "blas_one_thread",
           "torch_threads", "search_threads", "limit_process_threads", "codec_threads", "set_codec_threads"]

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
TORCH_SEARCH_THREADS = 2  # torch's share of a search: the tail's batched convolutions gain from a second thread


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


def limit_process_threads(n: int = 1, torch_n: int | None = None, load_torch: bool = False) -> None:
    """For worker initialisers and servers: the thread variables default to ``n`` (an explicit
    setting in the environment wins; read by libraries loaded later) and, when torch is loaded
    (or ``load_torch``), its intra-op pool gets ``torch_n`` threads (default ``n``). Call it
    before the heavy imports; call it again once they are done to reach a torch they loaded."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, str(int(n)))
    if load_torch:
        import torch  # noqa: F401
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(n if torch_n is None else torch_n))


_BLAS: list = [None, -1]  # the controller, and the module count when it scanned


def _controller():
    """The process's threadpoolctl controller: the library scan (threadpoolctl's
    ``threadpool_limits`` repeats it, ~1 ms a call) runs again only once modules were imported
    since the last, as one may bring its own BLAS (scipy ships a second OpenBLAS)."""
    if _BLAS[0] is None or _BLAS[1] != len(sys.modules):
        from threadpoolctl import ThreadpoolController

        ctl = ThreadpoolController()
        _BLAS[:] = [ctl, len(sys.modules)]
    return _BLAS[0]


@contextmanager
def blas_threads(n: int):
    """numpy's BLAS (OpenBLAS, MKL) limited to ``n`` threads inside the block, restored after."""
    with _controller().limit(limits=n, user_api="blas"):
        yield


@contextmanager
def blas_one_thread():
    """One thread for numpy's BLAS (OpenBLAS, MKL) inside the block: the same float summation
    order on every machine, and no thread hand-offs for the small products a codec makes, which
    cost more than the products themselves when other processes share the cores."""
    with blas_threads(1):
        yield


@contextmanager
def torch_threads(n: int):
    """torch's intra-op pool set to ``n`` threads inside the block; the previous count comes back after."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


_POOLS = threading.local()


@contextmanager
def search_threads(n: int = 1):
    """BLAS limited to ``n`` threads around a search, torch to at most TORCH_SEARCH_THREADS
    (never raised, so a process that runs searches back to back never resizes its pool): the
    batches are small, and oversubscribed pools cost far more than they give. The tail's
    scores do not depend on torch's thread count. Re-entrant; the BLAS libraries are looked
    up once per process."""
    if getattr(_POOLS, "depth", 0):
        _POOLS.depth += 1
        try:
            yield
        finally:
            _POOLS.depth -= 1
        return
    import torch

    ctl = _controller()
    prev = torch.get_num_threads()
    want = min(prev, max(int(n), TORCH_SEARCH_THREADS))
    _POOLS.depth = 1
    try:
        if prev != want:
            torch.set_num_threads(want)
        with ctl.limit(limits=n, user_api="blas"):
            yield
    finally:
        _POOLS.depth = 0
        if prev != want:
            torch.set_num_threads(prev)


_CODEC = [1]


def set_codec_threads(n: int) -> None:
    """Threads one cloud's encoder and decoder may use (``-T`` on a single file): the ``points``
    codec codes its ring segments in parallel. The bytes never depend on it."""
    _CODEC[0] = max(1, int(n))


def codec_threads() -> int:
    """The count :func:`set_codec_threads` set (1 by default)."""
    return _CODEC[0]
