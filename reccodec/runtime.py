"""Process-level tuning for the command line and the peer's processes (no heavy imports).

A codec call allocates and frees numpy temporaries of a few hundred kB to a few MB. glibc
serves blocks above its mmap threshold (128 kB, growing only slowly) with fresh ``mmap`` pages
and returns them on ``free``, so every call page-faults its buffers in again: on a KITTI scan
that is ~1,000 faults per range-image decode, a third of its time. :func:`keep_freed_memory`
keeps such blocks in the heap instead (up to ``MMAP_THRESHOLD`` per block, ``TRIM_THRESHOLD``
of free memory kept before returning any to the system). The cost is resident memory of the
order of the largest working set, which a codec process reuses on its next call anyway.

Library users decide for their own process; the ``reccodec`` command (the peer included) and
the peer's decoding workers call it. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["keep_freed_memory", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

MMAP_THRESHOLD = 32 << 20  # glibc's ceiling on 64-bit builds
TRIM_THRESHOLD = 64 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds once per process; True when they were set."""
    global _done
    if _done is None:
        _done = False
        if sys.platform.startswith("linux"):
            try:
                mallopt = ctypes.CDLL(None).mallopt  # the process's own symbols: libc's when it is glibc
            except (OSError, AttributeError):  # musl, or no libc found: leave malloc alone
                return False
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
            _done = bool(ok) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
