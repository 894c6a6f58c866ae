"""Live view of a lapd run over the Foxglove WebSocket protocol (``lapd-foxglove-node``)."""
