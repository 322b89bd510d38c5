"""Per-vertex outputs derived from refined vertex maps: colours, confidence, write-mode combination.

Plain numpy, no bpy: the Blender layer calls these on the arrays the core returned and writes the results
to the meshes. A map ``m_i0`` has one entry per vertex of target i: the reference vertex matched to it.
"""

from __future__ import annotations

import numpy as np

WRITE_MODES = ("REPLACE", "ADD", "MAX")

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


def combine(old: np.ndarray | None, new: np.ndarray, mode: str) -> np.ndarray:
    """Merge `new` weights into `old` ((N,) each, or old None): REPLACE keeps new, ADD sums (clipped to 1),
    MAX keeps the larger."""
    if mode not in WRITE_MODES:
        raise ValueError(f"write mode must be one of {WRITE_MODES}, got {mode!r}")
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
