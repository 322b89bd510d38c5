"""Landmarks on a partial scan: user-picked vertex pairs choose the part's orientation and steer its rigid alignment.

A mirrored scan (a left-right flip) keeps every geodesic distance of the subject, but no rotation brings it over
the reference: it needs a reflection, which the extrinsic chain of core.partial (a similarity found by RANSAC)
never tries, and its SHOT descriptors, which are handed, point at the wrong side. With landmarks the part is tried
as it is and as its mirror image (:func:`reflected`); in each orientation RANSAC runs on that orientation's SHOT
matches with every hypothesis holding landmarks (core.align.ransac_with_landmarks), and the orientation whose
motion carries more landmarks within LANDMARK_TOL, then more matches, is kept (a symmetric shape's mirror image
fits its matches as well as the shape: only the landmarks tell them apart). Reflecting the part's copy changes
neither its spectrum nor its vertex ids, so the rest of the chain runs on it unchanged.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .align import ransac_with_landmarks
from .settings import Settings
from .shot import SurfaceShot, describe, descriptor_map

# x -> -x; any reflection serves, the rigid motion found afterwards supplies the rest
REFLECTION = np.array([-1.0, 1.0, 1.0])
# a rigid motion carries a landmark when it sends it within this fraction of sqrt(area of the full shape) of its
# partner: the tips of the generated scans' posed limbs lie up to 0.1 off the body's motion (core.synthetic, 24
# scans), a mirror image's off-plane landmarks several times that (Suzanne's ear tip: 0.8)
LANDMARK_TOL = 0.2


def reflected(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mirror image (x -> -x) of a mesh, vertices (N, 3) and faces (F, 3): the faces are reversed so that its
    normals still point outwards (SHOT, ICP and the deformation compare normals)."""
    return vertices * REFLECTION, np.ascontiguousarray(faces[:, ::-1])


@dataclass(frozen=True)
class SteeredPart:
    """The part in the orientation its landmarks choose, ready for core.partial's chain.

    reversing: the part was reflected (vertices, faces: the copy to match, in the full shape's units);
    descriptors: its SHOT (core.shot.describe); descr_nn (N_M,): their nearest descriptors on the full shape;
    motion: (R (3, 3), t (3,), inliers (s,) bool) of the landmark-steered RANSAC on the samples' matches;
    inliers: the share of the samples' matches that motion carries, per orientation tried; carried: the landmarks it
    carries within LANDMARK_TOL, per orientation tried.
    """

    reversing: bool
    vertices: np.ndarray
    faces: np.ndarray
    descriptors: SurfaceShot
    descr_nn: np.ndarray
    motion: tuple[np.ndarray, np.ndarray, np.ndarray]
    inliers: dict[str, float]
    carried: dict[str, int]


def steer_part(
    vertices_m: np.ndarray,
    faces_m: np.ndarray,
    descr_m: SurfaceShot,
    descr_nn_m: np.ndarray,
    vertices_n: np.ndarray,
    descr_n: SurfaceShot,
    samples: np.ndarray,
    landmarks: tuple[np.ndarray, np.ndarray],
    *,
    tol: float,
    unit: float,
    settings: Settings,
    describe_settings: dict,
    name: str = "part",
) -> SteeredPart:
    """The part M (vertices_m (N_M, 3) in N's units, faces_m, its SHOT descr_m and their nearest descriptors on N,
    descr_nn_m (N_M,)) as it is or reflected, whichever its landmarks agree with, against the full shape N
    (vertices_n, its SHOT descr_n).

    landmarks: ((l,) vertex ids on M, (l,) their partners on N), clean ids. samples (s,): the part vertices whose
    SHOT matches feed RANSAC (inlier distance ``tol``; a landmark is carried within LANDMARK_TOL * ``unit``, unit =
    sqrt(area of N)); the reflected part is described (core.shot.describe) with ``describe_settings``, as descr_m.
    """
    lm_m, lm_n = landmarks
    tried = {}
    for reversing in (False, True):
        V, F = reflected(vertices_m, faces_m) if reversing else (vertices_m, faces_m)
        if reversing:
            descr = describe(V, F, **describe_settings, name=name)
            nn = descriptor_map(descr, descr_n)
        else:
            descr, nn = descr_m, descr_nn_m
        *motion, carried = ransac_with_landmarks(V[samples], vertices_n[nn[samples]], V[lm_m], vertices_n[lm_n],
                                                 tol, LANDMARK_TOL * unit, seed=settings.seed)
        tried[reversing] = (SteeredPart(reversing, V, F, descr, nn, tuple(motion), {}, {}), int(carried.sum()))
    # more landmarks carried, then more matches; a tie keeps the part as it is
    best = max(tried, key=lambda r: (tried[r][1], tried[r][0].motion[2].sum(), not r))
    names = {False: "preserving", True: "reversing"}
    chosen = tried[best][0]
    return dataclasses.replace(chosen, inliers={names[r]: float(p.motion[2].mean()) for r, (p, _) in tried.items()},
                               carried={names[r]: count for r, (_, count) in tried.items()})
