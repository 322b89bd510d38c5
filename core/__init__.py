"""roifmap core: dense shape correspondence with functional maps, pure numpy/scipy (never imports bpy).

Public API: ``refine_collection`` (the groupwise ROI-focused refinement of a collection, paper Alg. 2) and its
``CollectionResult``, ``match_pair`` (two shapes, full or partial), ``Settings`` (every parameter, paper
defaults), ``PairMaps``, ``compute_spectrum``, the errors ``MeshError`` and ``RoiError`` and ``Cancelled``
(raise it in a progress callback to stop); evaluation in ``core.evaluate``; ``python -m core`` is the command
line. A pair ``(i, j)`` always means from shape i to shape j; ``x_ab[q]`` is the vertex of b matched to vertex
q of a.
"""

from .collection import Cancelled, CollectionResult, RoiError, refine_collection
from .mesh import MeshError, MeshReport
from .pairwise import PairMaps, match_pair
from .settings import Settings
from .spectra import Spectrum, compute_spectrum

__all__ = [
    "Cancelled",
    "CollectionResult",
    "MeshError",
    "MeshReport",
    "PairMaps",
    "RoiError",
    "Settings",
    "Spectrum",
    "compute_spectrum",
    "match_pair",
    "refine_collection",
]
__version__ = "0.1.0"
