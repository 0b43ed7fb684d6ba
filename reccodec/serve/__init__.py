"""The map-sharing peer (``reccodec serve``): a durable map archive answering loop-closure
queries from latents over HTTP, and its client (``reccodec send``, ``query --peer``).
The API is specified in docs/PROTOCOL.md."""
