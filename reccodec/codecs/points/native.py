"""The points codec's compiled libraries, loaded through ctypes (built at install from the C
sources beside this file; each module keeps a pure-Python reference for when one is missing)."""

from __future__ import annotations

import ctypes
import importlib.util


def native_library(name: str):
    """``reccodec.codecs.points.<name>`` as a ctypes library, or None when it was not built."""
    try:
        spec = importlib.util.find_spec(f"reccodec.codecs.points.{name}")
        if spec is None or not spec.origin:
            return None
        return ctypes.CDLL(spec.origin)
    except (OSError, ImportError):
        return None
