"""What refine_collection returns: every stage's vertex maps (computed when asked), the ROI on every shape,
precise point maps and diagnostics."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .cclb import latent_p2p
from .executor import InProcess, Task
from .mesh import CleanMesh, p2p_to_user
from .network import EdgeMaps, compose
from .pointmap import corner_points, point_map_from_embeddings

STAGES = ("initial", "pairwise", "groupwise", "roi")


@dataclass
class CollectionResult:
    """Vertex maps of every stage, the ROI on every shape and diagnostics.

    vertex_map(i, j, stage) -> (N_i,) int64 vertex ids on shape j. Stages: "initial" (the automatic or the
    user's initial maps), "pairwise" (ZoomOut, or for partial pairs the extrinsic refinement or Bidirectional
    Partial ZoomOut, of each edge), "groupwise" (the consistent refinement of core.groupwise on the global
    harmonics) and "roi" (global and localized harmonics: the paper's method). "initial" and "pairwise"
    answer the network's edges and every pair with the reference on one
    side (composed along the network's shortest path where no edge joins them); "groupwise" and "roi"
    answer every pair. Each vertex map is computed when first asked for (one nearest-neighbour search
    over both shapes) and kept. A result of refine_collection(..., last_stage=s) answers the stages up
    to s.
    point_map(i, j, stage) -> (face ids (N_i,), barycentric (N_i, 3)): the same maps to points on triangles.
    roi_mask(i) (N_i,) bool: the ROI on shape i that its localized harmonics were built on.
    roi_function(i) (N_i,) float in [0, 1]: the functional (low-pass) transfer of the reference's ROI.
    covered(i) (N_0,) bool or None: in a partial collection, the reference vertices with a counterpart on
    shape i.
    failed: {i: reason} for the instances that could not be refined (invalid mesh, or no successful match
    joining them to the reference); asking for their maps raises ValueError with the reason. The other
    shapes are refined without them.
    diagnostics: timings per stage, warnings, per-shape ROI area in the user's units, the LMH weights and
    their ROI mass, CCLB weights, cycle costs and latent column norms.
    """

    names: list[str]
    edges: list[tuple[int, int]]
    failed: dict[int, str]
    diagnostics: dict
    _order: list[int]
    _maps: dict[str, dict[tuple[int, int], np.ndarray] | EdgeMaps]
    _roi_masks: list[np.ndarray]
    _roi_functions: list[np.ndarray]
    _covered: list[np.ndarray | None]
    _embeddings: dict[str, list[np.ndarray]]
    _cleans: list[CleanMesh]
    _paths: dict[tuple[int, int], list[int]] = field(default_factory=dict)
    _last_stage: str = "roi"
    # {stage: per position the part vertices keeping their pairwise image (core.synchronize), or None}
    _trusted: dict = field(default_factory=dict)
    # per position: a partial scan's vertices placed onto the reference by its pairwise map (core.groupwise)
    _placed: list[np.ndarray | None] = field(default_factory=list)
    _landmarks: dict = field(default_factory=dict)  # {(i, j) positions: (rows on i, their images on j)}
    _searches: list = field(default_factory=list)  # per position its SearchIndex (core.recovery) or None

    @property
    def n_shapes(self) -> int:
        return len(self.names)

    def _check_shape(self, i) -> int:
        """The position of shape i in the refined arrays (failed shapes are left out of them)."""
        if not isinstance(i, (int, np.integer)) or not 0 <= i < self.n_shapes:
            raise IndexError(f"shape index must be an integer in [0, {self.n_shapes}), got {i!r}")
        if int(i) in self.failed:
            raise ValueError(f"{self.names[i]} was not refined: {self.failed[int(i)]}")
        return self._order.index(int(i))

    def vertex_map(self, i: int, j: int, stage: str = "roi") -> np.ndarray:
        """(N_i,) int64: the vertex of shape j matched to each vertex of shape i at ``stage``."""
        i, j = self._check_shape(i), self._check_shape(j)
        self._check_stage(stage)
        if i == j:
            return np.arange(len(self._cleans[i].from_user), dtype=np.int64)
        return p2p_to_user(self._clean_map(i, j, stage), self._cleans[i], self._cleans[j])

    def _check_stage(self, stage) -> None:
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        if STAGES.index(stage) > STAGES.index(self._last_stage):
            raise ValueError(f"stage {stage!r} was not computed: refine_collection ran with "
                             f"last_stage={self._last_stage!r}")

    def point_map(self, i: int, j: int, stage: str = "roi") -> tuple[np.ndarray, np.ndarray]:
        """Precise point map i -> j: (face_ids (N_i,) int64 indexing the faces passed for shape j, barycentric
        (N_i, 3) float64, non-negative, rows summing to 1). Vertex q of i maps to the point
        sum_k barycentric[q, k] * V_j[faces_j[face_ids[q], k]].

        At "groupwise" and "roi" each vertex maps to the point of j's triangles whose interpolated latent
        embedding is nearest to its own (Ezuz & Ben-Chen 2017, named in seed §6.4; core.pointmap); the answer
        refines vertex_map(i, j, stage), whose image is a corner of the first candidate triangles. In a partial
        collection that embedding is the scans' joint placement on the reference (core.synchronize). At "pairwise"
        between a partial scan and the reference the embedding is extrinsic: the scan placed onto the reference
        by its pairwise map (the smooth deformation of core.synchronize.placed_part), each vertex mapping to the
        nearest point of the other's triangles around its vertex-map image. Elsewhere at "initial" and
        "pairwise", with no embedding to interpolate, the image is the matched vertex itself (weight 1 on that
        corner of one of its faces).
        """
        self.vertex_map(i, j, stage)  # checks the shapes and the stage
        a, b = self._check_shape(i), self._check_shape(j)
        clean_i, clean_j = self._cleans[a], self._cleans[b]
        p2p = np.arange(len(clean_i.vertices)) if a == b else self._clean_map(a, b, stage)
        if stage in self._embeddings and a != b:
            emb = self._embeddings[stage]
            faces, bary = point_map_from_embeddings(emb[a], emb[b], clean_j.faces, p2p_ij=p2p)
            kept, _ = self._latent_limits(a, b, stage)
            if kept is not None:  # a kept pairwise image or a landmark's partner is that vertex itself
                faces[kept], bary[kept] = corner_points(p2p[kept], clean_j.faces)
        elif stage == "pairwise" and (placed := self._placement(a, b)) is not None:
            faces, bary = point_map_from_embeddings(*placed, clean_j.faces, p2p_ij=p2p)
        else:
            faces, bary = corner_points(p2p, clean_j.faces)
        # clean faces keep the corner order of the user faces they come from
        return clean_j.face_to_user[faces][clean_i.from_user], bary[clean_i.from_user]

    def _clean_map(self, i: int, j: int, stage: str) -> np.ndarray:
        """(n_i,) the vertex map i -> j between the clean meshes."""
        maps = self._maps[stage]
        if (i, j) in maps:
            return maps[(i, j)]
        if stage in self._embeddings:
            emb = self._embeddings[stage]
            maps[(i, j)] = latent_map(emb[i], emb[j], *self._latent_limits(i, j, stage), self._search(j),
                                      sharp=stage == "roi")
            return maps[(i, j)]
        if 0 not in (i, j):
            name_i, name_j = self.names[self._order[i]], self.names[self._order[j]]
            raise ValueError(
                f"stage {stage!r} answers the network's edges and pairs with the reference only; "
                f"({name_i} -> {name_j}) is neither: use 'groupwise' or 'roi'"
            )
        if (i, j) not in self._paths:
            name_i, name_j = self.names[self._order[i]], self.names[self._order[j]]
            raise ValueError(f"stage {stage!r}: the network has no vertex maps leading from {name_i} to {name_j}; "
                             "use 'groupwise' or 'roi'")
        image = compose(maps, self._paths[(i, j)], len(self._cleans[i].vertices))
        maps[(i, j)] = image
        return image

    def _search(self, i: int):
        """The search index of the shape at position i, or None (searched exhaustively)."""
        return self._searches[i] if i < len(self._searches) else None

    def _latent_limits(self, i: int, j: int, stage: str) -> tuple:
        """latent_map's (fixed rows, their images) for the positions i -> j at ``stage``: in a partial collection a
        part's trusted vertices keep their pairwise image of the reference (core.synchronize.trusted_vertices);
        landmarks keep their partners."""
        kept = self._trusted.get(stage)
        trusted = kept[i] if kept is not None and j == 0 else None
        rows = np.zeros(0, dtype=np.int64) if trusted is None else np.flatnonzero(trusted)
        images = self._clean_map(i, j, "pairwise")[rows] if len(rows) else rows
        if (i, j) in self._landmarks:
            lm_rows, lm_images = self._landmarks[(i, j)]
            rows, images = np.concatenate([rows, lm_rows]), np.concatenate([images, lm_images])
        return (rows, images) if len(rows) else (None, None)

    def vertex_maps(self, requests, runner=None, progress=None):
        """Yield ((i, j, stage), vertex_map(i, j, stage)) for each (i, j, stage) of ``requests``, one at a time.

        The groupwise and roi maps not computed yet run as tasks on ``runner`` (core.executor; default this
        process), each shape's embedding sent there once; they are not kept in the result, so that a caller
        writing them out holds one dense map at a time. progress : optional callable(done, total, label) as
        those tasks run.
        """
        runner = runner or InProcess()
        requests = list(requests)
        for i, j, stage in requests:  # every request checked before any task runs
            self._check_shape(i)
            self._check_shape(j)
            self._check_stage(stage)
        shared: dict = {}

        def embedding(stage: str, p: int):
            if (stage, p) not in shared:
                shared[(stage, p)] = runner.share(self._embeddings[stage][p], f"embedding-{stage}-{self._order[p]}")
            return shared[(stage, p)]

        remote, tasks = [], []
        for i, j, stage in requests:
            a, b = self._check_shape(i), self._check_shape(j)
            if stage in self._embeddings and a != b and (a, b) not in self._maps[stage]:
                remote.append((i, j, stage))
                limits = self._latent_limits(a, b, stage)
                tasks.append(Task(latent_map, (embedding(stage, a), embedding(stage, b), *limits, self._search(b),
                                               stage == "roi"),
                                  f"map-{stage}-{i}-{j}", f"{stage} map {self.names[i]} -> {self.names[j]}"))
        handles = dict(zip(remote, runner.run(tasks, progress), strict=True))
        for i, j, stage in requests:
            if (i, j, stage) not in handles:
                yield (i, j, stage), self.vertex_map(i, j, stage)
                continue
            a, b = self._check_shape(i), self._check_shape(j)
            (p2p,) = runner.fetch([handles.pop((i, j, stage))])
            yield (i, j, stage), p2p_to_user(p2p, self._cleans[a], self._cleans[b])

    def _placement(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(extrinsic embedding of a, of b) for a pair of a partial scan placed onto the reference and the
        reference (positions), else None."""
        for part, other in ((a, b), (b, a)):
            if other == 0 and part < len(self._placed) and self._placed[part] is not None:
                reference = self._cleans[0].vertices
                return (self._placed[a], reference) if part == a else (reference, self._placed[b])
        return None

    def _check_roi(self, i) -> int:
        p = self._check_shape(i)
        if p >= len(self._roi_masks):
            raise ValueError(f"the ROI was not carried to {self.names[i]}: refine_collection ran with "
                             f"last_stage={self._last_stage!r} (the ROI transfer belongs to the 'roi' stage)")
        return p

    def roi_mask(self, i: int) -> np.ndarray:
        p = self._check_roi(i)
        clean = self._cleans[p]
        return self._roi_masks[p][clean.from_user] & clean.represented

    def roi_function(self, i: int) -> np.ndarray:
        p = self._check_roi(i)
        clean = self._cleans[p]
        return np.where(clean.represented, self._roi_functions[p][clean.from_user], 0.0)

    def covered(self, i: int) -> np.ndarray | None:
        covered, reference = self._covered[self._check_shape(i)], self._cleans[0]
        return None if covered is None else covered[reference.from_user] & reference.represented


def latent_map(emb_i: np.ndarray, emb_j: np.ndarray, rows: np.ndarray | None = None, images: np.ndarray | None = None,
               search_j=None, sharp: bool = False) -> np.ndarray:
    """(n_i,) vertex map i -> j (clean meshes) from the latent embeddings emb_i (n_i, d), emb_j (n_j, d).

    rows (r,) of i take the given images (r,) instead of their latent ones (kept pairwise images, landmarks);
    search_j : j's search index (core.recovery) or None; sharp : the roi stage's embeddings (core.cclb.latent_p2p).
    """
    image = latent_p2p(emb_i, emb_j, search_j, sharp=sharp)
    if rows is not None:
        image[rows] = images
    return image


__all__ = ["CollectionResult", "STAGES", "latent_map"]
