"""Scan Context, the hand-crafted place-recognition baseline: see :mod:`reccodec.search.scancontext`
(the search package holds it because every frame's place code is a quantized Scan Context)."""

from ..search.scancontext import *  # noqa: F401,F403
from ..search.scancontext import __all__  # noqa: F401
