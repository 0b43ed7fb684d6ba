"""Place recognition on RecNet latents, ĉ = T(β_query, β_map) (Sec. III-D of the paper): the names
the rest of the package and its users import, gathered from the modules that define them.

- :mod:`.types`: :class:`Entry`, :class:`Match`, :class:`Query`, :class:`Scores`;
- :mod:`.encode`: queries from points, latents and `.rec` frames, at yaw rolls of the range image;
- :mod:`.reader`: latents read from `.rec` files (headers, recnet payloads);
- :mod:`.database`: :class:`LatentDB` (coarse pass, int8 prefilter, tail or learned descriptor);
- :mod:`.align`: the residual column shift and the yaw it reports;
- :mod:`.descriptors`: pooled, learned and coarse descriptors, int8 dot products;
- :mod:`.place` and :mod:`.fused`: the place code and its fusion with the latent;
- :mod:`.query`: a whole search of `.rec` files, as ``reccodec query`` runs it.
"""

from __future__ import annotations

from ..threads import search_threads
from .align import best_shift
from .database import COARSE_KEEP, DEFAULT_PREFILTER, LatentDB
from .descriptors import dot_int8, pooled_descriptor, quantize_rows
from .encode import DEFAULT_ROLLS, col_px, encode_query, query_from_latent, query_from_points, query_from_rec
from .reader import read_rec_latents
from .types import Entry, Match, Query, Scores

__all__ = [
    "Entry", "Match", "Query", "Scores", "LatentDB", "col_px", "encode_query", "query_from_latent",
    "query_from_points", "query_from_rec", "read_rec_latents", "pooled_descriptor", "DEFAULT_ROLLS",
    "DEFAULT_PREFILTER", "COARSE_KEEP", "best_shift", "dot_int8", "quantize_rows", "search_threads",
]
