"""roifmap core: dense shape correspondence with functional maps, pure numpy/scipy (never imports bpy).

Public API: ``match_pair`` (two full shapes), ``Settings`` (every parameter, paper defaults), ``PairMaps``,
``compute_spectrum``, ``MeshError``; evaluation in ``core.evaluate``. A pair ``(i, j)`` always means from
shape i to shape j; ``x_ab[q]`` is the vertex of b matched to vertex q of a.
"""

from .mesh import MeshError, MeshReport
from .pairwise import PairMaps, match_pair
from .settings import Settings
from .spectra import Spectrum, compute_spectrum

__all__ = ["MeshError", "MeshReport", "PairMaps", "Settings", "Spectrum", "compute_spectrum", "match_pair"]
__version__ = "0.1.0"
