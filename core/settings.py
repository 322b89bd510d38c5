"""Every parameter of the chain, with the seed paper's defaults (dossier §18) unless noted."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .fspm import FSPMSettings


@dataclass(frozen=True)
class Settings:
    """Parameters of the correspondence chain. All spectral quantities refer to unit-area shapes.

    Spectra
      laplacian: "mesh" (robust intrinsic-Delaunay Laplacian, default) or "point_cloud" (the paper's choice).
      eigsh_sigma: shift of shift-invert, slightly negative because L is singular.
      spectrum_budget: a mesh of more vertices is solved on a coarse space of spectrum_budget / 4 smoothed
        aggregates, refined on the full mesh by one inverse-iteration and a Rayleigh-Ritz step (core.spectra):
        eigenvalues within 1e-4 (50k vertices) to 7e-4 (200k) of Lanczos on the whole mesh, in 0.45x its time at
        200k; 0: always the exact solve. Meshes up to 40k vertices are solved exactly, as before.
    Descriptors (full shapes)
      descriptor: "wks" (paper) or "hks".
      descriptor_energies: number of WKS energies (HKS times) computed (paper: 100).
      descriptor_step: keep every n-th descriptor column (paper: 5, i.e. 20 descriptors).
      descriptor_k: eigenpairs the descriptors are built from (None: the fitted size ``fit_k``).
    Initial functional map (full shapes)
      fit_k: size of the fitted functional map (paper: 60).
      w_descr, w_lap, w_dcomm, w_orient: weights of descriptor preservation, Laplacian commutativity,
        descriptor commutativity and orientation preservation (paper: 1, 0.1, 1, 1). The weights are
        relative: each term is divided by its mean curvature (see fmap.absolute_weights).
      lap_mask: "resolvent" (Ren et al. 2019, bounded; default) or "standard" ((lam_i - lam_j)^2).
    Refinement
      refine: "zoomout" (each direction on its own, dossier §8) or "bijective" (dossier §9).
      zoomout_k_final: final basis size (ZoomOut's usual 100).
      zoomout_step: growth of the basis per iteration.
      zoomout_samples: vertices (farthest-point samples) of the shape a map starts from that the iterations
        query, each against every vertex of the other shape, with a least-squares fit weighted by each sample's
        cell mass; 0 = all vertices. The final vertex map is always dense. At 1500, with the two settings below,
        the median edge's error is 0.990-1.000 x a dense ZoomOut's from the same start on FAUST, the TOSCA cats
        and cactus (the ablation is in bench/README.md).
      zoomout_dense_sizes: the first sizes of the iteration that run on every vertex even so: they decide which
        fixed point ZoomOut reaches (without, 4 of the 34 cactus edges ended 10-27 % behind a dense ZoomOut).
      zoomout_bijective_final: weight of the bijectivity term when a pair's two final functional maps recover its
        vertex maps together (Bijective ZoomOut's recovery, dossier §9; match_pair and the pairwise stage);
        0: each direction from its own map. At 0.5 the median edge is 0.5-1 % ahead of a dense ZoomOut on FAUST
        and the cats, where each direction alone was up to 0.5 % behind.
      search_budget: a shape of more vertices is never searched whole: every nearest-vertex search among its
        vertices (the vertex maps of every stage, ZoomOut's and the consistent refinement's images) compares a
        query with the samples of its cells (prefixes of the zoomout_samples farthest-point samples), then with
        the vertices within two rings of cells around the nearest one (core.recovery): a cost linear in the vertex
        count instead of quadratic. Up to this size the search is exhaustive, as before; 0: always exhaustive.
        On a generated pair of 50k vertices it gives the exhaustive answer for 99.99 % of the vertices of a
        dense map in 0.08x its time (tests/test_recovery.py checks >= 99 % at 20k).
      zoomout_k_init: basis size ZoomOut starts from when it refines given vertex maps
        (refine_collection's initial_maps; dossier §18: 20).
    Partial shapes (match_pair(..., partial=True): a is the part, b the full shape)
      partial_init: "descriptor" (SHOT nearest neighbours, default), "fspm" (paper) or "descriptor_nn" (SHOT
        nearest neighbours + partial ZoomOut; also the automatic fallback, with a warning, when FSPM fails
        its sanity check). On the PFARM scans raw SHOT neighbours (mean error 0.29 / 0.27) beat FSPM
        (0.48 / 0.32) and descriptor_nn (0.44 / 0.35), and they cost no spectral solve.
      partial_refine: "extrinsic" (default; core.align: a rigid motion found by RANSAC from the initial map's
        and SHOT's matches, trimmed ICP, a smooth deformation of the part spanned by its first eigenfunctions,
        nearest vertices) or "spectral" (Bidirectional Partial ZoomOut, seed Alg. 1). Real scans are
        another body in another pose than the template; Alg. 1 then moves even a near-exact start away
        (PFARM cut-4--13-2: 0.008 -> 0.46), while the extrinsic refinement does not assume isometry.
        It needs no common frame; a part in another length unit is divided by its estimated scale first.
      partial_scale: the part's length unit against the full shape's (part units per full unit: 1000 for a scan
        in mm against a reference in m); 0 (default) estimates it (core.partial.estimate_part_scale: the same
        unit, unit conversions, the ratio of median edge lengths, else a search, each scored by the SHOT matches
        one rigid motion carries on the part divided by it, refined by a similarity fit). SHOT's radius is
        absolute, so descriptors are compared only after. The scale is in the pair's diagnostics.
      partial_scale_min_area: smallest share of the full shape's area a part in other units may cover; with the
        full cover it bounds the scales tried (sqrt(area ratio) x [0.8, 1 / sqrt(this)]; the same unit is tried
        for smaller parts too). Much smaller, a part fits inside SHOT's support and RANSAC's tolerance and every
        motion seems to agree.
      partial_scale_step: ratio of consecutive scales of the search.
      partial_scale_agree: a candidate scale agrees with its matches when the similarity fitted to them moves
        it by at most this share, and they carry at least partial_fail_inliers.
      partial_scale_unit_agree: the same for a unit (the same unit or a conversion), which is then kept exactly: a
        scan of another subject or pose fits a few per cent off (PFARM, same unit: 0.86-1.17).
      partial_scale_accept: share of the part's sampled matches an agreeing guess (a unit, the edge ratio) must
        carry to be taken without the search (PFARM at its unit: 12-42 %; another object: 2 %). A part none of
        whose scales agrees is not matched (core.partial.PartialMatchError).
      partial_confidence_samples: samples of the data-free confidence of a finished part -> full map
        (core.partial.map_confidence: the share of samples whose geodesic distances the map keeps); 0: off.
      partial_confidence_tol: the median relative geodesic deviation a consistent sample may have.
      partial_suspect_confidence, partial_fail_confidence: below these confidences the match's verdict is
        "suspect" or "failed" (diagnostics "verdict", with a warning that says why; the add-on writes a suspect
        target and marks it so, and writes nothing on a failed one). A part none of whose scales agrees with its
        descriptor matches is not matched at all (core.partial.PartialMatchError; refine_collection reports the
        shape failed).
      partial_fail_inliers: the least share of a part's sampled matches one motion must carry for its scale to
        agree (another object: 2 %; PFARM scans 12-42 %, Suzanne's half 70 %).
      partial_align_tol: RANSAC inlier distance, a fraction of sqrt(area of the full shape).
      partial_align_samples: farthest-point samples of the part (core.partial.part_samples) whose matches feed
        RANSAC and ICP.
      partial_deform_sizes: part eigenfunction counts of the deformation's coarse-to-fine steps.
      partial_geodesic_anchors: candidate anchors of the extrinsic refinement's geodesic correction (limbs in
        another pose than the template's); 0 turns it off.
      shot_radius_rel: SHOT support radius as a fraction of sqrt(area of the full shape), used on both.
      shot_bins: SHOT cosine bins (paper: 16, i.e. 512 dimensions).
      shot_max_neighbors: a mesh whose SHOT ball holds more vertices than this on average (a scan of scan
        density: 85k vertices over half a body, ~7000) is described at and from one vertex per cell of a grid of
        that density (core.shot.surface_support), each carrying its cell's area, so the cost follows the area,
        not the vertex count; every vertex takes its cell's descriptor. Every shared PFARM cut holds <= 576.
        0: every vertex; otherwise at least 50 (five times the neighbours a descriptor needs).
      fspm: FSPM parameters (core.fspm.FSPMSettings, paper values).
      inversion_fill: "random" (paper) or "nearest": how the full -> part inversion fills unhit vertices.
      partial_k_full: final full-shape basis size of Bidirectional Partial ZoomOut (paper: 60).
      partial_iters: its iterations n_ZM (paper: 5).
      partial_k_init: its starting partial size (None: min(20, r / 2)).
      partial_part_eigs: eigenpairs computed on the part (must exceed the estimated rank).
      partial_trust_tol: in a partial collection, the groupwise and roi stages keep a part vertex's pairwise image
        where the part's joint placement (core.synchronize) lands within this many mean edge lengths of the
        reference of it (0 turns it off): near-exact pairwise maps stay exact. Elsewhere a part's images of the
        reference are the reference vertices nearest to its placement. Half an edge: a placement that close to a
        vertex is nearest to it anyway, unless the vertices are irregular; a whole edge kept every image of the
        generated partial collection, whose pairwise maps are off by one ring on a quarter of its ROI vertices.
      partial_containment: in a partial collection two instances are matched directly only when at least
        this share (by area) of the smaller one's coverage of the reference lies in the other's: partial
        matching assumes the part lies inside the full shape, and a pair of scans cut differently breaks
        that. Other instance pairs are joined through the reference (1 keeps only nested pairs).
    Groupwise step (core.refine_collection, paper Alg. 2; dossier §11-§15)
      roi_transfer: "pointwise" (u_i = u_0 o T_i0, default) or "functional" (low-pass through C_0i): how the
        reference ROI is carried to each shape before the localized harmonics are built on it.
      cclb_k, cclb_m, cclb_k_init, cclb_step, cclb_ratio: the groupwise and roi stages are a multiscale
        consistent refinement (Consistent ZoomOut; core.groupwise): from the pairwise maps, at basis sizes
        k_init, + cclb_step, ..., K = cclb_k it alternates functional maps on the samples, a consistent latent
        basis of M = cclb_ratio * k vectors and vertex maps from the latent embeddings. cclb_k = 0 (default)
        takes the pairwise stage's resolution, zoomout_k_final: below it the latent maps resolve fewer
        frequencies than the maps they start from (the seed paper's single CCLB at K 40 / M 30 lost to ZoomOut
        at 100 on every collection measured). cclb_m = 0 (default) is M = int(cclb_ratio * K) at every size; a
        given cclb_m sets the ratio to cclb_m / K. cclb_k_init is the groupwise stage's first size, 0 (default)
        the final one (one consistent pass): a restart from a coarse size corrects gross errors (cats, 10
        shapes, all vertices: 0.0395 pairwise -> 0.0318 from 20) but blurs near-exact matches (camel 2-cycle
        error 0.764 in one pass, 0.907 from 20; cats' ROI 0.0080 -> 0.0106).
      roi_samples: farthest-point samples of each shape's ROI (the support of its localized harmonics) added
        to the samples in the roi stage, which pulls the localized maps back there and weighs the ROI more in
        every functional map of that stage (ROI error / sqrt(area), pairwise -> roi with 500 / 1500 / 2000: cats,
        11 shapes, 0.0080 -> 0.0071 / 0.0059 / 0.0056; cactus, 10 shapes, 0.0070 -> 0.0053 / 0.0045 / 0.0048).
      roi_k_init: first basis size of the roi stage, which runs the same refinement from the pairwise maps with
        the localized harmonics joining the embedding at every size (cats, 5 shapes, ROI error: pairwise 0.0064,
        roi from 40 0.0067, from the groupwise maps 0.0088-0.0106). It also runs at the final size alone
        (with latent_beta_final) and keeps the run whose maps distort the shapes less (diagnostics["roi_start"]).
      lmh_k, lmh_m: number K' of localized manifold harmonics per shape and M' of local latent vectors
        (paper: K' = 20, M' = 6-10).
      lmh_mode: "auto" (per shape, the smallest locality weight whose harmonics keep on average at least
        lmh_mass_target of their mass inside the ROI; beyond the paper), "relative" (mu = lmh_mu * lam_K,
        eta = lmh_eta * lam_K on the unit-area shape) or "absolute" (the paper's Table 1 values, in the
        user's units: mu and eta have units 1/area).
      lmh_mu, lmh_eta: locality and orthogonality weights, read as lmh_mode says ("auto" uses lmh_eta as in
        "relative" and searches mu).
      lmh_mass_target: mean ROI mass fraction the "auto" mode aims for.
      cycle_weights: CCLB edge weights of the groupwise and roi stages: "round_trip" (default: each edge weighed
        by how far its pairwise maps' round trip i -> j -> i strays, w = 1 / (1 + d_ij / median d),
        core.groupwise.round_trip_weights), "adjacency" (1 on every edge) or "icsm" (pyFM's cycle-consistency
        weights, with the correct composition order). bench/collection.py, mean error / sqrt(area), all | ROI,
        adjacency -> round_trip: cactus groupwise 0.0076 | 0.0054 -> 0.0067 | 0.0054 (pairwise 0.0070 | 0.0050;
        its exact map 7 -> 0 stays exact), roi 0.0057 | 0.0045 -> 0.0046 | 0.0048; cats groupwise 0.0375 ->
        0.0351, roi 0.0273 | 0.0058 -> 0.0268 | 0.0058; camel groupwise cycle error 0.835 -> 0.839 (pyFM 0.887).
        icsm's linear program blames as few edges as it can, so an edge shared by two bad triangles is switched
        off even when it is the good one (cactus groupwise 0.00748), and the dossier's noisy-network test also
        favours adjacency over icsm (§23).
      lmh_complement: the localized harmonics are orthogonal to this many global harmonics (of the reference's
        band on a part).
      latent_beta: weight of the local (LMH) block against the global block in the pointwise recovery, relative
        to sqrt(ROI area share) (the localized harmonics are that much larger on the ROI than the global ones,
        so 1 weighs a localized and a global function alike there; the paper's unweighted Eq. 7 is
        1 / sqrt(share)). With 10 localized against 90 global latent vectors, 4 lets the localized block
        lead on the ROI, as the paper's single pass at K 40 / M 30 did.
      latent_beta_final: latent_beta of the roi stage's run at the final size alone (the roi stage also runs from
        roi_k_init and keeps the start whose maps distort the shapes less, core.groupwise.map_distortion). There
        the global harmonics already resolve the ROI as finely as the pairwise maps, and a leading localized
        block only blurs them: generated 5 x 2500, seeds 0 / 1 / 2, roi ROI error 0.0031 / 0.0031 / 0.0035 with
        4, 0.0029 / 0.0029 / 0.0027 with 1 (pairwise 0.0033 / 0.0031 / 0.0029), and the lower distortion too.
    Partial collections (core.synchronize: the groupwise and roi stages place every scan onto the reference at
    once, a smooth deformation each, held together where the scans overlap)
      sync_coupling: weight of the scans' agreement on their overlaps against their closest points on the
        reference (0: each scan placed alone). ROI error / sqrt(area), pairwise -> placed alone -> together with
        1: PFARM 13-2 0.0383 -> 0.0381 -> 0.0175, SPRING0028 0.0190 -> 0.0161 -> 0.0167, the generated partial
        collection 0.0050 -> 0.0042 -> 0.0039 (a scan that sees the chest only at its cut had slid along it:
        0.083 -> 0.016).
      sync_roi_weight: the roi stage continues the groupwise placement for as many rounds again, weighing each
        scan's closest points and overlaps by 1 + this x the ROI carried to it, normalised to mean 1 over the scan,
        so that its smooth placement fits the ROI first and its balance with the other scans stays the groupwise
        stage's. ROI error / sqrt(area) (bench/collection.py rows), groupwise -> roi with 16: 13-2 0.01714 ->
        0.01526, SPRING0028 0.01668 -> 0.01608, generated 0.00389 -> 0.00299. Measured with the overlap tolerance
        in reference spacings alone (generated groupwise 0.00360): with 0 (the groupwise stage continued alone)
        0.0154, 0.01661, 0.00325; with 4: 0.01528, 0.01622, 0.00290; from the groupwise stage's own start
        instead, 4: 0.01729, 0.01591, 0.00370, losing to groupwise on two.
    Reproducibility
      seed: seeds every random choice (sampling start, inversion fill).
    """

    laplacian: str = "mesh"
    eigsh_sigma: float = -1e-3
    spectrum_budget: int = 40_000
    descriptor: str = "wks"
    descriptor_energies: int = 100
    descriptor_step: int = 5
    descriptor_k: int | None = None
    fit_k: int = 60
    w_descr: float = 1.0
    w_lap: float = 0.1
    w_dcomm: float = 1.0
    w_orient: float = 1.0
    lap_mask: str = "resolvent"
    refine: str = "zoomout"
    zoomout_k_final: int = 100
    zoomout_step: int = 5
    zoomout_samples: int = 1500
    zoomout_dense_sizes: int = 1
    zoomout_bijective_final: float = 0.5
    search_budget: int = 10_000
    zoomout_k_init: int = 20
    partial_init: str = "descriptor"
    partial_refine: str = "extrinsic"
    partial_align_tol: float = 0.05
    partial_align_samples: int = 1000
    partial_scale: float = 0.0
    partial_scale_min_area: float = 0.05
    partial_scale_step: float = 1.25
    partial_scale_agree: float = 0.1
    partial_scale_unit_agree: float = 0.25
    partial_scale_accept: float = 0.06
    partial_confidence_samples: int = 40
    partial_confidence_tol: float = 0.25
    partial_suspect_confidence: float = 0.6
    partial_fail_confidence: float = 0.3
    partial_fail_inliers: float = 0.05
    partial_deform_sizes: tuple[int, ...] = (4, 8, 12, 16, 20, 30)
    partial_geodesic_anchors: int = 60
    shot_radius_rel: float = 0.12
    shot_bins: int = 16
    shot_max_neighbors: int = 600
    fspm: FSPMSettings = field(default_factory=FSPMSettings)
    inversion_fill: str = "random"
    partial_k_full: int = 60
    partial_iters: int = 5
    partial_k_init: int | None = None
    partial_part_eigs: int = 100
    partial_containment: float = 0.9
    partial_trust_tol: float = 0.5
    roi_transfer: str = "pointwise"
    cclb_k: int = 0
    cclb_m: int = 0
    cclb_k_init: int = 0
    cclb_step: int = 5
    cclb_ratio: float = 0.9
    roi_samples: int = 1500
    roi_k_init: int = 40
    lmh_complement: int = 40
    lmh_k: int = 20
    lmh_m: int = 10
    lmh_mode: str = "auto"
    lmh_mu: float = 30.0
    lmh_eta: float = 1e4
    lmh_mass_target: float = 0.95
    cycle_weights: str = "round_trip"
    latent_beta: float = 4.0
    latent_beta_final: float = 1.0
    sync_coupling: float = 1.0
    sync_roi_weight: float = 16.0
    seed: int = 0

    def __post_init__(self):
        choices = {
            "laplacian": ("mesh", "point_cloud"),
            "descriptor": ("wks", "hks"),
            "refine": ("zoomout", "bijective"),
            "lap_mask": ("resolvent", "standard"),
            "partial_init": ("descriptor", "fspm", "descriptor_nn"),
            "partial_refine": ("extrinsic", "spectral"),
            "inversion_fill": ("random", "nearest"),
            "roi_transfer": ("pointwise", "functional"),
            "lmh_mode": ("auto", "relative", "absolute"),
            "cycle_weights": ("round_trip", "icsm", "adjacency"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"Settings.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in (
            "fit_k",
            "zoomout_k_final",
            "zoomout_step",
            "zoomout_k_init",
            "descriptor_energies",
            "descriptor_step",
            "shot_bins",
            "partial_k_full",
            "partial_iters",
            "partial_part_eigs",
            "partial_align_samples",
            "cclb_step",
            "roi_k_init",
            "lmh_k",
            "lmh_complement",
            "lmh_m",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"Settings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("partial_geodesic_anchors", "zoomout_dense_sizes", "spectrum_budget", "search_budget"):
            if getattr(self, name) < 0:
                raise ValueError(f"Settings.{name} must be >= 0, got {getattr(self, name)}")
        if not (np.isfinite(self.eigsh_sigma) and self.eigsh_sigma < 0):
            raise ValueError(f"Settings.eigsh_sigma must be negative (the Laplacian is singular), got "
                             f"{self.eigsh_sigma}")
        if self.shot_max_neighbors != 0 and self.shot_max_neighbors < 50:
            raise ValueError(f"Settings.shot_max_neighbors must be 0 (every vertex) or >= 50, got "
                             f"{self.shot_max_neighbors}")
        if not (np.isfinite(self.partial_trust_tol) and self.partial_trust_tol >= 0):
            raise ValueError(f"Settings.partial_trust_tol must be >= 0, got {self.partial_trust_tol}")
        if not (np.isfinite(self.partial_scale) and self.partial_scale >= 0):
            raise ValueError(f"Settings.partial_scale must be 0 (estimate) or a scale > 0, got {self.partial_scale}")
        if not 0 < self.partial_scale_min_area <= 1:
            raise ValueError(f"Settings.partial_scale_min_area must lie in (0, 1], got {self.partial_scale_min_area}")
        if not (np.isfinite(self.partial_scale_step) and self.partial_scale_step > 1):
            raise ValueError(f"Settings.partial_scale_step must be > 1, got {self.partial_scale_step}")
        for name in ("partial_scale_agree", "partial_scale_unit_agree", "partial_scale_accept",
                     "partial_confidence_tol", "partial_suspect_confidence", "partial_fail_confidence",
                     "partial_fail_inliers"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"Settings.{name} must be >= 0, got {getattr(self, name)}")
        if self.partial_confidence_samples < 0 or self.partial_confidence_samples == 1:
            raise ValueError(f"Settings.partial_confidence_samples must be 0 (off) or >= 2, got "
                             f"{self.partial_confidence_samples}")
        if not (np.isfinite(self.partial_align_tol) and self.partial_align_tol > 0):
            raise ValueError(f"Settings.partial_align_tol must be > 0, got {self.partial_align_tol}")
        if not self.partial_deform_sizes or min(self.partial_deform_sizes) < 1:
            raise ValueError(f"Settings.partial_deform_sizes must be basis sizes >= 1, got {self.partial_deform_sizes}")
        if self.zoomout_k_final < max(self.fit_k, self.zoomout_k_init):
            raise ValueError(
                f"Settings.zoomout_k_final ({self.zoomout_k_final}) must be >= fit_k ({self.fit_k}) and "
                f"zoomout_k_init ({self.zoomout_k_init})"
            )
        if self.zoomout_samples < 0 or 0 < self.zoomout_samples <= self.zoomout_k_final:
            raise ValueError(
                f"Settings.zoomout_samples must be 0 (all vertices) or more than zoomout_k_final "
                f"({self.zoomout_k_final}): least squares on fewer samples than basis functions is underdetermined; "
                f"got {self.zoomout_samples}"
            )
        if min(self.cclb_k, self.cclb_m, self.cclb_k_init, self.roi_samples) < 0:
            raise ValueError(f"Settings: cclb_k, cclb_m, cclb_k_init and roi_samples must be >= 0 (0: automatic / "
                             f"none), got {self.cclb_k}, {self.cclb_m}, {self.cclb_k_init}, {self.roi_samples}")
        if self.cclb_m > self.consistent_k or self.lmh_m > self.lmh_k:
            raise ValueError(
                f"Settings: latent sizes cannot exceed their bases (cclb_m {self.cclb_m} <= cclb_k "
                f"{self.consistent_k}, lmh_m {self.lmh_m} <= lmh_k {self.lmh_k})"
            )
        if not 0 < self.cclb_ratio <= 1:
            raise ValueError(f"Settings.cclb_ratio must lie in (0, 1], got {self.cclb_ratio}")
        if not 0 < self.partial_containment <= 1:
            raise ValueError(f"Settings.partial_containment must lie in (0, 1], got {self.partial_containment}")
        if not 0 < self.lmh_mass_target < 1:
            raise ValueError(f"Settings.lmh_mass_target must lie in (0, 1), got {self.lmh_mass_target}")
        for name in ("w_descr", "w_lap", "w_dcomm", "w_orient", "lmh_mu", "lmh_eta", "latent_beta", "latent_beta_final",
                     "sync_coupling", "sync_roi_weight", "zoomout_bijective_final"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"Settings.{name} must be a finite weight >= 0, got {value}")

    @property
    def n_eigs(self) -> int:
        """Eigenpairs each shape needs."""
        return max(self.fit_k, self.zoomout_k_final, self.descriptor_k or 0, self.consistent_k, self.lmh_complement)

    @property
    def consistent_k(self) -> int:
        """The final basis size K of the groupwise and roi stages (cclb_k, or zoomout_k_final when 0)."""
        return self.cclb_k or self.zoomout_k_final

    @property
    def latent_ratio(self) -> float:
        """M / K of the consistent latent bases (cclb_m / K when cclb_m is given, else cclb_ratio)."""
        return self.cclb_m / self.consistent_k if self.cclb_m else self.cclb_ratio

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]
