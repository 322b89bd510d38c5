"""Per-vertex outputs derived from refined vertex maps: colours, confidence, write-mode combination.

Plain numpy, no bpy: the Blender layer calls these on the arrays the core returned and writes the results
to the meshes. A map ``m_i0`` has one entry per vertex of target i: the reference vertex matched to it.
"""

from __future__ import annotations

import numpy as np

WRITE_MODES = ("REPLACE", "ADD", "MAX")
TRANSFER_MODES = (*WRITE_MODES, "MIX")  # Transfer More also mixes: old + factor * (new - old)

# Two-colour ramp for the ROI (grey outside, warm orange inside): readable on any shading and in print.
_OUTSIDE = np.array([0.62, 0.64, 0.68])
_INSIDE = np.array([0.95, 0.33, 0.05])


def coordinate_colors(vertices: np.ndarray) -> np.ndarray:
    """(N, 4) float32 RGBA: the coordinates of (N, 3) `vertices` normalised to [0, 1] per axis as RGB."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    rgb = (vertices - lo) / np.where(hi > lo, hi - lo, 1.0)
    return np.hstack([rgb, np.ones((len(vertices), 1))]).astype(np.float32)


def roi_colors(values: np.ndarray) -> np.ndarray:
    """(N, 4) float32 RGBA blending grey (0) to orange (1) by (N,) `values`, clipped to [0, 1]."""
    t = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)[:, None]
    rgb = (1.0 - t) * _OUTSIDE + t * _INSIDE
    return np.hstack([rgb, np.ones((len(t), 1))]).astype(np.float32)


def round_trip_confidence(
    vertices_i: np.ndarray, area_i: float, m_i0: np.ndarray, m_0i: np.ndarray, covered_i: np.ndarray | None
) -> np.ndarray:
    """(N_i,) float32 in [0, 1]: how well target vertex q comes back to itself through the reference.

    q -> p = m_i0[q] on the reference -> q' = m_0i[p] on the target; d = |x_q - x_q'| in the target's units.
    confidence = exp(-(d / h)^2) with h = 5 % of sqrt(area_i), so 1 is an exact round trip and values fall
    off over a few percent of the shape's size; 0 where p has no counterpart on a partial target
    (``covered_i`` (N_0,) bool False).
    vertices_i (N_i, 3), m_i0 (N_i,) ids on the reference, m_0i (N_0,) ids on the target.
    """
    back = m_0i[m_i0]
    d = np.linalg.norm(vertices_i - vertices_i[back], axis=1)
    h = 0.05 * np.sqrt(area_i)
    conf = np.exp(-np.square(d / h))
    if covered_i is not None:
        conf[~covered_i[m_i0]] = 0.0
    return conf.astype(np.float32)


def combine(old: np.ndarray | None, new: np.ndarray, mode: str, factor: float = 1.0) -> np.ndarray:
    """Merge `new` weights into `old` ((N,) or (N, w) each, or old None): REPLACE keeps new, ADD sums (clipped
    to 1), MAX keeps the larger, MIX blends old + factor * (new - old) (a missing old counts as 0, as a vertex
    outside a group has weight 0)."""
    if mode not in TRANSFER_MODES:
        raise ValueError(f"write mode must be one of {TRANSFER_MODES}, got {mode!r}")
    if mode == "MIX":
        base = np.zeros_like(new) if old is None else old
        return base + float(factor) * (new - base)
    if old is None or mode == "REPLACE":
        return new
    if mode == "ADD":
        return np.minimum(old + new, 1.0)
    return np.maximum(old, new)


def triangle_area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Total area of the (T, 3) `triangles` over (N, 3) `vertices`."""
    e1 = vertices[triangles[:, 1]] - vertices[triangles[:, 0]]
    e2 = vertices[triangles[:, 2]] - vertices[triangles[:, 0]]
    return float(0.5 * np.linalg.norm(np.cross(e1, e2), axis=1).sum())


def interpolate(values: np.ndarray, triangles: np.ndarray, faces: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Values at points on triangles: (N,) or (N, w) per-vertex `values` of a mesh with (T, 3) `triangles`, at
    the points (faces (M,) triangle ids, bary (M, 3) weights of their corners) -> (M,) or (M, w) float64."""
    corners = np.asarray(values, dtype=np.float64)[triangles[faces]]  # (M, 3) or (M, 3, w)
    weights = bary if corners.ndim == 2 else bary[:, :, None]
    return (corners * weights).sum(axis=1)


def nearest_corner(triangles: np.ndarray, faces: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(M,) the corner vertex of each point's triangle with the largest weight (for values that cannot be
    interpolated: integers, booleans)."""
    return triangles[faces, np.argmax(bary, axis=1)]


def face_majority(values: np.ndarray, loop_poly: np.ndarray, n_faces: int) -> np.ndarray:
    """(n_faces,) int64: per face, the most frequent of the (L,) integer `values` of its loops (`loop_poly` (L,)
    the face of each loop); ties go to the smallest value, faces without loops get 0."""
    values = np.asarray(values, dtype=np.int64)
    pairs, counts = np.unique(np.stack([loop_poly, values], axis=1), axis=0, return_counts=True)
    # per face: highest count first, then the smallest value; np.unique sorted the pairs by (face, value)
    order = np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))
    pairs = pairs[order]
    first = np.ones(len(pairs), dtype=bool)
    first[1:] = pairs[1:, 0] != pairs[:-1, 0]
    out = np.zeros(n_faces, dtype=np.int64)
    out[pairs[first, 0]] = pairs[first, 1]
    return out
