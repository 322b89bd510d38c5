"""Helpers the core tests share: mesh neighbourhoods to judge a vertex map's miss by."""

import numpy as np


def one_ring(faces: np.ndarray, n: int) -> list[set]:
    """Per vertex of a mesh with n vertices, the set of its edge neighbours."""
    ring = [set() for _ in range(n)]
    for a, b in ((0, 1), (1, 2), (2, 0)):
        for u, v in zip(faces[:, a], faces[:, b], strict=True):
            ring[u].add(v)
            ring[v].add(u)
    return ring
