"""Place recognition from `.rec` files: a header-only latent database, yaw search and tail scoring."""
