"""udon-mesh: multi-robot neural implicit mapping with UDON over lossy links.

Layers, bottom-up (one concept per module):
``map`` (hash grid, one-blob, decoders, field) -> ``optim`` (rendering, losses, keyframes, mapper)
-> ``consensus`` (UDON and baselines, I/O-free) -> ``sim`` (in-process driver) / ``agent`` (Zenoh driver);
``data`` (datasets) and ``evaluation`` (meshing, metrics) stand beside them. Bytes live in ``transport``.
"""

__version__ = "0.1.0"
