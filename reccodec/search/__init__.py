"""Place recognition from `.rec` files: a header-only latent database, yaw search and tail scoring."""

from .query import SearchResult, search_frame, search_points  # noqa: E402,F401
