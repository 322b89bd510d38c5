"""Bench: groupwise refinement with an ROI focus (`core.refine_collection`) in the form of the seed paper's Table 2.

Six collections (the shared ones read in place, see `../shared/data/README.md`), shape 0 the reference:
- `camel_gallop`: 10 poses, pose 1 the reference, its 30 noisy maps passed as `initial_maps` (the network of
  pyFM's functional-map-network example). No truth: scored by the 2-cycle error a -> b -> a over the 30 maps
  (seed Table 2, dossier §16), geodesic on pose a in % of its bounding-box diagonal, all vertices and ROI
  vertices (`result.roi_mask(a)`, the same mask for every row).
- `cactus` (same connectivity: truth = identity) and the `tosca_5k` cats (`.vts` truth): automatic initial
  maps (the network of paper Fig. 2). Error of `vertex_map(i, 0, stage)` against the truth, geodesic on the
  reference, in % of its bbox diagonal and / sqrt(its area), over all truth rows and over the ROI rows (the
  rows whose reference vertex lies in the reference ROI: the reference ROI pulled back through the truth).
- partial collections, `refine_collection(..., partial=True)` with the default Settings: each PFARM subject
  of `pfarm_partial` (`pfarm-13-2`, `pfarm-SPRING0028`: the full SMPL shape the reference, its five cuts the
  instances, `.map` truth part -> full) and the demo's generated collection (`demo-partial`:
  `make_collection(5, 2500, seed=0, partial=True)`, truth `truth(i, 0)`, rows cut away dropped). Scored as
  cactus and cats; an instance without ROI truth rows is listed and left out of the ROI mean. Targets (issue
  11): roi ROI error <= 0.85 x pairwise's (<= it below 0.005) and < groupwise's; roi and groupwise
  all-vertex errors <= pairwise's.
Rows: our stages (initial, pairwise, groupwise, roi) and pyFM's consistent ZoomOut (`pyFM.FMN`, pyfmaps) on the
same initial maps and network edges, with the settings of pyFM's camel example notebook; on the camel also
pyFM's pairwise ZoomOut, and our groupwise and roi stages at the default CCLB sizes (the main rows there use
pyFM's final sizes K = 80, M = 72). Our times include the vertex maps each row scores (they are computed
on request); on the camel the groupwise row is timed by its own run with `last_stage="groupwise"` (no ROI
transfer, no localized harmonics: what pyFM's consistent ZoomOut computes too), checked to give the same maps
as the full run. On cactus and the cats also the pairwise stage per edge against pyFM's dense ZoomOut from our
fitted functional map (issue 16, bench/dense_zoomout.py). Targets are printed as PASS/FAIL, not asserted; the exit
status is 0.

    .venv/bin/python bench/collection.py [--data ../shared/data] [--shapes N]
                                         [--only camel|cactus|cats|pfarm-13-2|pfarm-SPRING0028|demo-partial]
                                         [--quick] [--geodesic graph|heat] [--json out/collection.json]
"""

import argparse
import dataclasses
import importlib.metadata
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from bench.datasets import (  # noqa: E402
    DEFAULT_DATA_DIR,
    PFARM_FULL,
    load_faust_shape,
    load_pfarm_cut,
    numbered_shapes,
    pfarm_cuts,
    read_camel_maps,
    read_off,
    read_ply,
)
from bench.dense_zoomout import print_refinement_targets, pyfm_dense_zoomout, refinement_targets  # noqa: E402
from core import Settings, refine_collection  # noqa: E402
from core.evaluate import cycle_error, normalization_scale, pointwise_geodesic_error  # noqa: E402
from core.mesh import p2p_to_user  # noqa: E402
from core.pairmaps import prepare_shape  # noqa: E402
from core.pairwise import match_prepared, prepare_full_shape  # noqa: E402
from core.sampling import farthest_point_sampling  # noqa: E402
from core.spectra import clear_cache  # noqa: E402
from core.synthetic import ball_roi_faces, make_collection  # noqa: E402

# pyFM's functional-map-network example notebook (examples/functional_map_network/FMN_base.ipynb): maps of
# size 30 from the pointwise maps, then zoomout_refine(nit=10, step=5, subsample=3000, isometric=True,
# weight_type="icsm", cclb_ratio=0.9, n_jobs=1), i.e. consistent ZoomOut 30 -> 80.
PYFM_K_INIT = 30
PYFM_STEP = 5
PYFM_NIT = 10
PYFM_K_FINAL = PYFM_K_INIT + PYFM_NIT * PYFM_STEP
PYFM_SUBSAMPLE = 3000
PYFM_CCLB_RATIO = 0.9
# ROI: the edge-graph geodesic ball around a named reference vertex holding this share of the area
ROI_AREA_FRACTION = 0.08
TIME_RATIO_TARGET = 1.0 / 3.0
ALL_VERTEX_SLACK = (1.05, 0.002)  # "roi" all-vertex error <= 1.05 x groupwise + 0.002 (/ sqrt(area))
# partial collections (issue 11): roi ROI error <= 0.85 x pairwise's (<= pairwise's where that is below 0.005)
PARTIAL_ROI_RATIO = 0.85
PARTIAL_ROI_FLOOR = 0.005
# PFARM: the ROI is the ball holding 5 % of the full SMPL shape's area around vertex 624 of smpl-base-neutro,
# on the front of the chest. In that file y is up (feet at y = -1.16, head at +0.56), x runs across the
# T-posed arms (+-0.87) and +z is the front (the nose, argmax z of the head, is at z = +0.14). Vertex 624 =
# (0.103, 0.174, 0.089) is the front vertex (z > 0) nearest in (x, y) to (0.10, 0.175): the +x side of the
# chest at nipple height. It was chosen among the torso-front vertices (|x| < 0.15, |y| < 0.35, z > 0.03) as
# one whose ball holds >= 100 truth rows of the most cuts: 8 of the 10, every cut but the two leg cuts
# (cut-2--13-2, cut-4--SPRING0028, which hold no chest; no torso ball reaches 100 rows on 9 cuts). Rows
# in the ball per cut 1..5: 13-2 599, 0, 131, 114, 104; SPRING0028 373, 565, 565, 0, 379 (the bench prints
# them). A vertex on the midline (3074) leaves cut-5--13-2 (an arm and shoulder) with 15 rows only.
PFARM_ROI_VERTEX = 624
PFARM_ROI_AREA = 0.05
# the demo's partial collection and ROI (scripts/demo.py: ball of 10 % of the area around the left arm tip)
DEMO_SHAPES, DEMO_VERTICES, DEMO_SEED = 5, 2500, 0
DEMO_ROI_LANDMARK, DEMO_ROI_AREA = "arm_l", 0.10
QUICK_SHAPES = 5
COLLECTIONS = ("camel", "cactus", "cats", "pfarm-13-2", "pfarm-SPRING0028", "demo-partial")
QUICK_EVERY = 4  # --quick scores every 4th vertex (camel) or truth row (the others)
OUR_STAGES = ("initial", "pairwise", "groupwise", "roi")
LABELS = {
    "initial": "initial",
    "pairwise": "pairwise",
    "groupwise": "groupwise",
    "roi": "roi (ours)",
    "pyfm_czo": "pyFM consistent ZO",
    "pyfm_zoomout": "pyFM pairwise ZO",
    "placed_alone": "pairwise + placed alone",
}


class Collection:
    """One loaded collection: names, shapes [(V (N_i, 3), F (F_i, 3))], optional initial maps
    {(i, j): (N_i,) vertex ids on j}, optional truth rows [(m,) per shape, row k matching across shapes] or
    truth pairs {i: ((m_i,) vertices of shape i, (m_i,) their true vertices on the reference)} (partial
    instances), the ROI rule (a sentence), its center vertex on the reference and area fraction, our
    Settings. `partial`: refined with refine_collection(..., partial=True)."""

    def __init__(self, key, names, shapes, roi_rule, roi_center, settings, initial_maps=None, truth_rows=None,
                 truth_pairs=None, partial=False, roi_area=ROI_AREA_FRACTION, columns=None):
        self.key, self.names, self.shapes = key, names, shapes
        self.roi_rule, self.roi_center, self.settings = roi_rule, int(roi_center), settings
        self.initial_maps, self.truth_rows = initial_maps, truth_rows
        self.truth_pairs, self.partial, self.roi_area = truth_pairs, partial, roi_area
        self.columns = columns  # short table headers, one per instance (default: from the names)

    @property
    def has_truth(self):
        return self.truth_rows is not None or self.truth_pairs is not None

    def truth(self, i):
        """((m,) vertices of shape i, (m,) their true vertices on the reference)."""
        if self.truth_pairs is not None:
            return self.truth_pairs[i]
        return self.truth_rows[i], self.truth_rows[0]


def load_camel(data_dir):
    """camel_gallop with its 30 noisy maps; None when absent.

    Our ZoomOut runs 30 -> 80 (pyFM's); the groupwise stages' automatic sizes then end at pyFM's final ones
    (K = 80, M = int(0.9 x 80) = 72), so both latent bases resolve the same frequencies.
    """
    folder = data_dir / "camel_gallop"
    if not folder.is_dir():
        return None
    names = [f"camel-gallop-{k:02d}" for k in range(1, 11)]
    shapes = [read_off(folder / f"{name}.off") for name in names]
    maps = read_camel_maps(folder, [len(V) for V, _ in shapes])
    V = shapes[0][0]
    # y is up and the head points to +z in these files: the snout tip is the farthest vertex up and forward
    center = int(np.argmax(V[:, 1] + V[:, 2]))
    settings = Settings(zoomout_k_init=PYFM_K_INIT, zoomout_k_final=PYFM_K_FINAL)
    rule = "head: ball around the snout tip, argmax(y + z) on camel-gallop-01 (y up, head towards +z)"
    return Collection("camel", names, shapes, rule, center, settings, initial_maps=maps)


def load_cactus(data_dir, n_shapes):
    """The first n_shapes cactus poses (cactus0 the reference), truth = identity; None when absent."""
    folder = data_dir / "cactus"
    if not folder.is_dir():
        return None
    names = numbered_shapes(folder, "cactus", ".ply")[:n_shapes]
    shapes = [read_ply(folder / f"{name}.ply") for name in names]
    rows = [np.arange(len(V)) for V, _ in shapes]
    center = int(np.argmax(shapes[0][0][:, 1]))
    rule = "arm: ball around the tip of the arm on the +y side, argmax(y) on cactus0 (trunk along z)"
    return Collection("cactus", names, shapes, rule, center, Settings(), truth_rows=rows)


def load_cats(data_dir, n_shapes):
    """The first n_shapes TOSCA cats (cat0 the reference) with their .vts truth; None when absent."""
    folder = data_dir / "tosca_5k"
    if not folder.is_dir():
        return None
    names = numbered_shapes(folder, "cat", ".off")[:n_shapes]
    loaded = [load_faust_shape(folder, name) for name in names]
    shapes = [(V, F) for V, F, _ in loaded]
    rows = [r for _, _, r in loaded]
    # the tail runs along +y, the head is at -y: the nose tip is the vertex of smallest y
    center = int(np.argmin(shapes[0][0][:, 1]))
    rule = "head: ball around the nose tip, argmin(y) on cat0 (tail along +y, z up)"
    return Collection("cats", names, shapes, rule, center, Settings(), truth_rows=rows)


def load_pfarm(data_dir, subject):
    """One PFARM subject: the full SMPL shape (the reference) and its cuts (`.map` truth part -> full);
    None when absent."""
    folder = data_dir / "pfarm_partial"
    if not folder.is_dir():
        return None
    cuts = [c for c, s in pfarm_cuts(folder) if s == subject]
    if not cuts:
        return None
    V0, F0 = read_off(folder / "shapes" / f"{PFARM_FULL}.off")
    names, shapes, pairs = [PFARM_FULL], [(V0, F0)], {}
    for k, cut in enumerate(cuts, start=1):
        V, F, truth = load_pfarm_cut(folder, cut, subject, len(V0))
        names.append(f"cut-{cut}--{subject}")
        shapes.append((V, F))
        pairs[k] = (np.arange(len(V)), truth)
    rule = (f"chest front: ball around vertex {PFARM_ROI_VERTEX} of {PFARM_FULL} (the front vertex nearest "
            "(x, y) = (0.10, 0.175); y up, +z front), the torso-front vertex whose ball holds >= 100 truth "
            "rows of the most cuts")
    return Collection(f"pfarm-{subject}", names, shapes, rule, PFARM_ROI_VERTEX, Settings(), truth_pairs=pairs,
                      partial=True, roi_area=PFARM_ROI_AREA, columns=[f"cut{c}" for c in cuts])


def load_demo_partial():
    """The demo's generated partial collection (scripts/demo.py) with its ROI; truth(i, 0), rows whose true
    point was cut away (-1) dropped."""
    collection = make_collection(DEMO_SHAPES, DEMO_VERTICES, seed=DEMO_SEED, partial=True)
    ref = collection.shapes[0]
    names = ["reference"] + [f"scan_{i}" for i in range(1, DEMO_SHAPES)]
    shapes = [(s.vertices, s.faces) for s in collection.shapes]
    pairs = {}
    for i in range(1, DEMO_SHAPES):
        truth = collection.truth(i, 0)
        rows = np.flatnonzero(truth >= 0)
        pairs[i] = (rows, truth[rows])
    rule = (f"arm: the demo's ROI, ball around landmark {DEMO_ROI_LANDMARK!r} of the generated reference "
            f"(make_collection({DEMO_SHAPES}, {DEMO_VERTICES}, seed={DEMO_SEED}, partial=True))")
    return Collection("demo-partial", names, shapes, rule, ref.landmarks[DEMO_ROI_LANDMARK], Settings(),
                      truth_pairs=pairs, partial=True, roi_area=DEMO_ROI_AREA,
                      columns=[f"S{i}" for i in range(1, DEMO_SHAPES)])


def run_ours(col, roi_faces, settings, last_stage="roi"):
    """refine_collection up to last_stage and that stage's vertex maps on every edge (the result keeps them),
    cold spectra cache; returns (result, wall seconds of both)."""
    clear_cache()
    t = time.perf_counter()
    result = refine_collection(col.shapes, roi_faces, partial=col.partial, initial_maps=col.initial_maps,
                               settings=settings, names=col.names, last_stage=last_stage)
    for e in result.edges:
        result.vertex_map(*e, stage=last_stage)
    return result, time.perf_counter() - t


def pyfm_meshes(shapes, k):
    """pyFM TriMesh of each shape as in its example (area-normalised, centred, intrinsic Laplacian), k
    eigenpairs; returns (meshes, seconds)."""
    from pyFM.mesh import TriMesh

    t = time.perf_counter()
    meshes = [TriMesh(V, F, area_normalize=True, center=True).process(k=k, intrinsic=True) for V, F in shapes]
    return meshes, time.perf_counter() - t


def run_pyfm_network(meshes, vertex_maps, extra_pairs=()):
    """pyFM's consistent ZoomOut on the network of vertex_maps {(i, j): (N_i,) ids on j}.

    pyFM keys are reversed: its maps[(j, i)] is the functional map from j to i (size 30), the pull-back by
    our vertex map i -> j, and after the final CCLB its p2p[(j, i)] is again our vertex map i -> j.
    extra_pairs: (i, j) that are not edges but whose vertex map is wanted too (latent nearest neighbours, as
    pyFM's compute_p2p does on the edges).
    The edge weights are pyFM's "icsm" (the notebook's), which are fitted on the network's 3-cycles; a network
    without any (a partial collection's star: reference <-> each cut, no cut pair nested) gets pyFM's
    "adjacency" weights instead (icsm's would be NaN there and its CLB eigensolve fails: "Factor is exactly
    singular").
    Returns ({(i, j): (N_i,) int64}, seconds, weight type): subsample, FM conversion, zoomout_refine, final
    CCLB and vertex maps.
    """
    from pyFM.FMN import FMN
    from pyFM.spectral import mesh_p2p_to_FM
    from pyFM.spectral.nearest_neighbor import knn_query

    t = time.perf_counter()
    # pyFM's own subsample (FMN.compute_subsample: Euclidean farthest points) starts at an unseeded random
    # vertex; the same sampling with a seeded start keeps the row reproducible. pyFM wants one size for every
    # shape: smaller partial scans (PFARM cuts of 933 vertices) cap it at the smallest vertex count.
    size = min(PYFM_SUBSAMPLE, *(len(m.vertices) for m in meshes))
    subsample = np.stack([farthest_point_sampling(m.vertices, size, seed=0) for m in meshes])
    fms = {(j, i): mesh_p2p_to_FM(p2p, meshes[j], meshes[i], dims=PYFM_K_INIT) for (i, j), p2p in vertex_maps.items()}
    network = FMN(meshes)
    network.set_maps(fms)
    weight_type = "icsm" if has_3_cycle(vertex_maps) else "adjacency"
    network.zoomout_refine(nit=PYFM_NIT, step=PYFM_STEP, subsample=subsample, isometric=True,
                           weight_type=weight_type, cclb_ratio=PYFM_CCLB_RATIO, n_jobs=1, equals_id=False)
    # zoomout_refine leaves refined functional maps (size 80); read vertex maps off their CCLB, as the example
    network.compute_CCLB(m=int(PYFM_CCLB_RATIO * network.M), verbose=False)
    network.compute_p2p(complete=True, n_jobs=1)
    out = {(i, j): np.asarray(network.p2p[(j, i)], dtype=np.int64) for (i, j) in vertex_maps}
    for i, j in extra_pairs:
        if (i, j) not in out:
            latent_i, latent_j = network.get_LB(i, complete=True), network.get_LB(j, complete=True)
            out[(i, j)] = np.asarray(knn_query(latent_j, latent_i, k=1, n_jobs=1), dtype=np.int64)
    return out, time.perf_counter() - t, weight_type


def has_3_cycle(edges):
    """Whether the directed edges {(i, j), ...} hold a cycle i -> j -> k -> i (what pyFM's icsm weights need)."""
    edges = set(edges)
    return any((j, k) in edges and (k, i) in edges for i, j in edges for k in {b for a, b in edges if a == j})


def run_pyfm_pairwise(meshes, vertex_maps):
    """pyFM's ZoomOut 30 -> 80 on each vertex map alone (dense); returns ({(i, j): (N_i,)}, seconds)."""
    from pyFM.refine.zoomout import mesh_zoomout_refine_p2p

    t = time.perf_counter()
    out = {}
    for (i, j), p2p in vertex_maps.items():
        # mesh1 = j, mesh2 = i: p2p_21 is the map i -> j, and so is the refined p2p_21 it returns
        _, refined = mesh_zoomout_refine_p2p(p2p, meshes[j], meshes[i], PYFM_K_INIT, nit=PYFM_NIT, step=PYFM_STEP,
                                             return_p2p=True, n_jobs=1)
        out[(i, j)] = np.asarray(refined, dtype=np.int64)
    return out, time.perf_counter() - t


def sizes(settings):
    """The global CCLB sizes of a Settings, as a row label: "[K 80, M 72]"."""
    k = settings.consistent_k
    return f"[K {k}, M {max(1, int(settings.latent_ratio * k))}]"


def score_cycles(col, maps_by_row, roi_masks, method, every):
    """2-cycle errors a -> b -> a of every map (a, b) whose reverse exists, in % of bbox diagonal of pose a.

    maps_by_row: {row: {(a, b): (N_a,)}}; roi_masks[a] (N_a,) bool. Every `every`-th vertex is scored.
    Returns {row: {"a->b": {"all": %, "roi": %}}}; cycles are grouped by start pose so that each pose's
    geodesic rows are solved once.
    """
    edges = sorted(e for e in col.initial_maps if (e[1], e[0]) in col.initial_maps)
    out = {row: {} for row in maps_by_row}
    for a in range(len(col.shapes)):
        V, F = col.shapes[a]
        sample = np.zeros(len(V), dtype=bool)
        sample[::every] = True
        for row, maps in maps_by_row.items():
            for b in (j for i, j in edges if i == a):
                cycle = [a, b, a]
                out[row][f"{a}->{b}"] = {
                    "all": cycle_error(maps, cycle, V, F, mask=sample, method=method),
                    "roi": cycle_error(maps, cycle, V, F, mask=sample & roi_masks[a], method=method),
                }
    return out


def score_truth(col, maps_by_row, roi_0, method, every, instances):
    """Error of each map i -> 0 against the truth, geodesic on the reference.

    maps_by_row: {row: {i: (N_i,) ids on shape 0}}; roi_0 (N_0,) bool; instances: the shape ids scored. ROI
    rows are the truth rows whose reference vertex lies in roi_0; an instance without any has None in its ROI
    columns. Returns {row: {name_i: {"bbox_all", "bbox_roi" (%), "area_all", "area_roi" (/ sqrt(area))}}}.
    """
    V0, F0 = col.shapes[0]
    bbox = normalization_scale(V0, F0, "bbox_percent")
    sqrt_area = normalization_scale(V0, F0, "sqrt_area")
    out = {row: {} for row in maps_by_row}
    for i in instances:
        rows_i, truth_0 = (r[::every] for r in col.truth(i))
        in_roi = roi_0[truth_0]
        for row, maps in maps_by_row.items():
            dist = pointwise_geodesic_error(V0, F0, maps[i][rows_i], truth_0, normalize=None, method=method)
            roi = float(dist[in_roi].mean()) if in_roi.any() else None
            out[row][col.names[i]] = {
                "bbox_all": float(dist.mean() / bbox),
                "bbox_roi": None if roi is None else roi / bbox,
                "area_all": float(dist.mean() / sqrt_area),
                "area_roi": None if roi is None else roi / sqrt_area,
            }
    return out


def pairwise_vs_dense(col, result, settings, method, every):
    """Issue 16 on a full collection with truth rows: per network edge, our pairwise stage's map against pyFM's
    dense ZoomOut (bench/dense_zoomout.py) from the functional map our pairwise stage fitted, both directions.

    The fit is repeated here on the same prepared shapes with the network's orientation (a pair i < j is fitted
    j -> i, core.network.match_network); an instance pair's fit started from a map composed through the
    reference there, which reaches the same optimum (the energy is quadratic), so the initial maps agree (checked:
    "same_initial"). Errors: vertex_map(a, b) against the truth rows, geodesic on b / sqrt(area(b)).
    Returns {"edges": [...], "targets": refinement_targets}.
    """
    edges, ours, dense = [], [], []
    pairs = sorted({(min(i, j), max(i, j)) for i, j in result.edges})
    prepared, cleans, spectra = {}, {}, {}
    for i in sorted({x for pair in pairs for x in pair}):
        cleans[i], spectra[i] = prepare_shape(col.shapes[i], col.names[i], settings)
        prepared[i] = prepare_full_shape(cleans[i].vertices, cleans[i].faces, cleans[i].report, spectra[i], settings)
    for i, j in pairs:
        a, b = j, i
        pm = match_prepared(prepared[a], prepared[b], settings)
        same = float(np.mean(p2p_to_user(pm.initial_ab, cleans[a], cleans[b]) == result.vertex_map(a, b, "initial")))
        for src, dst, fm in ((a, b, pm.fm_ab), (b, a, pm.fm_ab.T)):
            t = time.perf_counter()
            ref = p2p_to_user(pyfm_dense_zoomout(fm, spectra[src], spectra[dst], settings.zoomout_k_final,
                                                 settings.zoomout_step), cleans[src], cleans[dst])
            seconds = time.perf_counter() - t
            rows_src, rows_dst = col.truth_rows[src][::every], col.truth_rows[dst][::every]
            V, F = col.shapes[dst]
            errors = [float(pointwise_geodesic_error(V, F, p2p[rows_src], rows_dst, method=method).mean())
                      for p2p in (result.vertex_map(src, dst, "pairwise"), ref)]
            edges.append({"edge": [src, dst], "ours": errors[0], "pyfm_dense": errors[1], "same_initial": same,
                          "pyfm_dense_seconds": seconds})
            ours.append(errors[0])
            dense.append(errors[1])
    return {"edges": edges, "targets": refinement_targets(ours, dense)}


def mean_scores(per_item):
    """{row: {item: {column: value}}} -> {row: {column: mean over the items where it is not None}}."""
    def mean(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    return {
        row: {c: mean([v[c] for v in items.values()]) for c in next(iter(items.values()))}
        for row, items in per_item.items()
    }


def run_collection(col, method, every, with_pyfm_pairwise):
    """Every run and score of one collection; returns its JSON record."""
    load_start = os.getloadavg()
    t_collection = time.perf_counter()
    V0, F0 = col.shapes[0]
    roi_faces = ball_roi_faces(V0, F0, col.roi_center, col.roi_area)
    print(f"\n== {col.key}: {len(col.shapes)} shapes ({', '.join(col.names)}), reference {col.names[0]}"
          f"{'; partial instances' if col.partial else ''}", flush=True)
    print(f"ROI rule: {col.roi_rule}; center vertex {col.roi_center}, {col.roi_area:.0%} of the area "
          f"({len(roi_faces)} faces)", flush=True)
    roi_truth_rows = None
    if col.has_truth:
        # the truth rows that the ROI error averages over (the same for every row of the table)
        ball = np.zeros(len(V0), dtype=bool)
        ball[F0[roi_faces].ravel()] = True
        roi_truth_rows = {col.names[i]: int(ball[col.truth(i)[1][::every]].sum()) for i in range(1, len(col.shapes))}
        print("ROI truth rows per instance: " + ", ".join(f"{k} {v}" for k, v in roi_truth_rows.items()), flush=True)

    result, ours_wall = run_ours(col, roi_faces, col.settings)
    timings = {k: float(v) for k, v in result.diagnostics["timings"].items()}
    method_name = "scans placed together" if col.partial else sizes(col.settings)
    print(f"ours ({method_name}): {ours_wall:.1f} s (" + ", ".join(f"{k} {v:.1f}" for k, v in timings.items())
          + ", the rest: the roi stage's vertex maps)", flush=True)
    start = result.diagnostics.get("roi_start")
    if start and start["distortion"]:
        print(f"roi stage from size {start['sizes'][0]} (map distortion by first size: " + ", ".join(
            f"{k} {v:.4f}" for k, v in start["distortion"].items()) + ")", flush=True)
    failed = {col.names[i]: reason for i, reason in result.failed.items()}
    for name, reason in failed.items():
        print(f"  not refined: {name}: {reason}", flush=True)
    instances = [i for i in range(1, len(col.shapes)) if i not in result.failed]
    groupwise_timings = None
    if not col.has_truth:
        # the time target compares like with like: our groupwise stage alone (no ROI transfer, no localized
        # harmonics), spectra and its vertex maps included, against pyFM's consistent ZoomOut
        alone, groupwise_wall = run_ours(col, roi_faces, col.settings, last_stage="groupwise")
        same = all(np.array_equal(alone.vertex_map(*e, stage="groupwise"), result.vertex_map(*e, stage="groupwise"))
                   for e in result.edges)
        groupwise_timings = {"wall": groupwise_wall, **alone.diagnostics["timings"], "same_maps_as_full_call": same}
        print(f"ours, groupwise alone: {groupwise_wall:.1f} s (" + ", ".join(
            f"{k} {v:.1f}" for k, v in alone.diagnostics["timings"].items()) + f"; same maps as the full call: {same})",
            flush=True)
    edge_maps = {e: result.vertex_map(*e, stage="initial") for e in result.edges}
    seconds = {
        "pairwise": timings["spectra"] + timings["pairwise"],
        "groupwise": ours_wall if groupwise_timings is None else groupwise_timings["wall"],
        "roi": ours_wall,
    }
    if col.has_truth:
        # our rows on the maps to the reference (every stage answers them), the network's edges for the cycles
        rows = {stage: {(i, 0): result.vertex_map(i, 0, stage=stage) for i in instances} for stage in OUR_STAGES}
    else:
        rows = {stage: {e: result.vertex_map(*e, stage=stage) for e in result.edges} for stage in OUR_STAGES}
    labels = {row: LABELS[row] for row in rows}
    for stage in ("groupwise", "roi"):
        # a partial collection's stages place the scans together (core.synchronize): no basis sizes to name
        labels[stage] = LABELS[stage] if col.partial else f"{LABELS[stage]} {sizes(col.settings)}"
    if col.partial:
        # the groupwise stages' joint placement without what makes it groupwise (the scans' overlaps) or ROI-focused:
        # each scan placed alone from its pairwise map, the same extrinsic polish
        alone, alone_wall = run_ours(col, roi_faces, dataclasses.replace(col.settings, sync_coupling=0.0,
                                                                         sync_roi_weight=0.0), "groupwise")
        rows["placed_alone"] = {(i, 0): alone.vertex_map(i, 0, stage="groupwise") for i in instances}
        labels["placed_alone"] = LABELS["placed_alone"]
        seconds["placed_alone"] = alone_wall
        print(f"ours, each scan placed alone: {alone_wall:.1f} s", flush=True)

    # pyFM on the shapes we refined (a failed instance has no initial maps), re-indexed 0..n-1
    alive = [0, *instances]
    index = {s: k for k, s in enumerate(alive)}
    local_maps = {(index[i], index[j]): p2p for (i, j), p2p in edge_maps.items()}
    pyfm_error, pyfm_timings, meshes, pyfm_weights = None, {}, None, None
    try:
        meshes, pyfm_spectra = pyfm_meshes([col.shapes[s] for s in alive], PYFM_K_FINAL)
        pyfm_timings["spectra"] = pyfm_spectra
        wanted = [(index[i], 0) for i in instances] if col.has_truth else []
        local_out, pyfm_network, pyfm_weights = run_pyfm_network(meshes, local_maps, extra_pairs=wanted)
        pyfm_timings["network"] = pyfm_network
        rows["pyfm_czo"] = {(alive[a], alive[b]): p2p for (a, b), p2p in local_out.items()}
        labels["pyfm_czo"] = LABELS["pyfm_czo"]
        seconds["pyfm_czo"] = pyfm_spectra + pyfm_network
        print(f"pyFM consistent ZoomOut: spectra {pyfm_spectra:.1f} s, network {pyfm_network:.1f} s ({pyfm_weights} "
              "weights)", flush=True)
    except Exception as err:  # pyFM is a reference row: its failure is reported, not fatal
        pyfm_error = f"{type(err).__name__}: {err}"
        print(f"pyFM consistent ZoomOut raised: {pyfm_error}", flush=True)
    if with_pyfm_pairwise and meshes is not None:
        local_out, pyfm_pairwise = run_pyfm_pairwise(meshes, local_maps)
        rows["pyfm_zoomout"] = {(alive[a], alive[b]): p2p for (a, b), p2p in local_out.items()}
        seconds["pyfm_zoomout"] = pyfm_spectra + pyfm_pairwise
        pyfm_timings["pairwise"] = pyfm_pairwise
        labels["pyfm_zoomout"] = LABELS["pyfm_zoomout"]
        print(f"pyFM pairwise ZoomOut: {pyfm_pairwise:.1f} s", flush=True)

    t = time.perf_counter()
    if not col.has_truth:
        masks = [result.roi_mask(i) for i in range(len(col.shapes))]
        per_item = score_cycles(col, rows, masks, method, every)
    else:
        to_ref = {row: {i: maps[(i, 0)] for i in instances} for row, maps in rows.items()}
        per_item = score_truth(col, to_ref, result.roi_mask(0), method, every, instances)
    scoring = time.perf_counter() - t
    vs_dense = None
    if col.truth_rows is not None and not col.partial:
        t = time.perf_counter()
        vs_dense = pairwise_vs_dense(col, result, col.settings, method, every)
        vs_dense["seconds"] = time.perf_counter() - t
        print_refinement_targets(f"{col.key} pairwise stage", vs_dense["targets"])
    record = {
        "shapes": col.names,
        "columns": col.columns,
        "partial": col.partial,
        "roi": {"rule": col.roi_rule, "center_vertex": col.roi_center,
                "center_position": [float(x) for x in V0[col.roi_center]], "area_fraction": col.roi_area,
                "faces": int(len(roi_faces)), "roi_vertices": [int(result.roi_mask(i).sum()) if i in alive else None
                                                               for i in range(len(col.shapes))],
                "truth_rows_in_roi": roi_truth_rows},
        "score": ("2-cycle error a->b->a, geodesic on a, % of bbox diagonal of a" if not col.has_truth else
                  "error of vertex_map(i, 0) vs truth, geodesic on the reference: % of its bbox diagonal "
                  "(bbox_*) and / sqrt(its area) (area_*); *_roi: the truth rows whose reference vertex lies in "
                  "the reference ROI (None for an instance without any: left out of the ROI mean)"),
        "settings_ours": col.settings.as_dict(),
        "labels": labels,
        "edges": [list(e) for e in result.edges],
        "failed": failed,
        "per_item": per_item,
        "mean": mean_scores(per_item),
        "roi_mean_leaves_out": ([] if not col.has_truth else
                                [name for name, v in next(iter(per_item.values())).items() if v["area_roi"] is None]),
        "seconds": seconds,
        "timings_ours": {"wall": ours_wall, **timings},
        "timings_groupwise_alone": groupwise_timings,
        "timings_pyfm": pyfm_timings,
        "pyfm_error": pyfm_error,
        "pyfm_weight_type": pyfm_weights,
        "pyfm_subsample": None if meshes is None else min(PYFM_SUBSAMPLE, *(len(m.vertices) for m in meshes)),
        "scoring_seconds": scoring,
        "pairwise_vs_dense_zoomout": vs_dense,
        "lmh": result.diagnostics.get("shapes", []),
        "roi_start": result.diagnostics.get("roi_start"),
        "warnings": result.diagnostics.get("warnings", []),
    }
    record["targets"] = targets(col, record)
    record["wall_seconds"] = time.perf_counter() - t_collection
    record["load_start"], record["load_end"] = list(load_start), list(os.getloadavg())
    return record


def truth_targets(mean):
    """Issue 11's targets for a collection with truth (/ sqrt(area)): the roi stage's ROI error <= 0.85 x the
    pairwise stage's (<= the pairwise stage's where that is below 0.005), < the groupwise stage's and, on a partial
    collection, < the pairwise maps' with the same extrinsic polish (each scan placed alone); the roi and groupwise
    all-vertex errors <= the pairwise stage's."""
    r, g, p = (mean[s] for s in ("roi", "groupwise", "pairwise"))
    a = mean.get("placed_alone")
    if p["area_roi"] is None:  # no instance has ROI truth rows
        roi_bound, roi_vs_pairwise, roi_vs_groupwise, roi_vs_alone = None, False, False, False
    else:
        roi_bound = p["area_roi"] * (1.0 if p["area_roi"] < PARTIAL_ROI_FLOOR else PARTIAL_ROI_RATIO)
        roi_vs_pairwise = bool(r["area_roi"] <= roi_bound)
        roi_vs_groupwise = bool(r["area_roi"] < g["area_roi"])
        roi_vs_alone = None if a is None else bool(r["area_roi"] < a["area_roi"])
    return {
        "roi_within_pairwise_bound_on_roi": roi_vs_pairwise,
        "roi_pairwise_bound": roi_bound,
        "roi_below_groupwise_on_roi": roi_vs_groupwise,
        "roi_below_placed_alone_on_roi": roi_vs_alone,
        "roi_all_within_pairwise": bool(r["area_all"] <= p["area_all"]),
        "groupwise_all_within_pairwise": bool(g["area_all"] <= p["area_all"]),
    }


def targets(col, record):
    """The bench's pass/fail targets for one collection."""
    mean = record["mean"]
    if col.partial:
        return truth_targets(mean)
    if col.has_truth:
        slack, offset = ALL_VERTEX_SLACK
        bound = slack * mean["groupwise"]["area_all"] + offset
        return {
            **truth_targets(mean),
            "roi_below_pairwise_on_roi": bool(mean["roi"]["area_roi"] < mean["pairwise"]["area_roi"]),
            "roi_all_within_groupwise_slack": bool(mean["roi"]["area_all"] <= bound),
            "roi_all_bound": bound,
        }
    t, full = record["timings_groupwise_alone"], record["timings_ours"]
    p = record["timings_pyfm"]
    if "pyfm_czo" not in mean:
        return {"pyfm_failed": True}
    ratio = t["wall"] / (p["spectra"] + p["network"])
    ratio_no_spectra = (t["wall"] - t["spectra"]) / p["network"]
    return {
        "groupwise_cycle_below_pyfm": bool(mean["groupwise"]["all"] <= mean["pyfm_czo"]["all"]),
        "time_ratio": ratio,
        "time_pass": bool(ratio <= TIME_RATIO_TARGET),
        "time_ratio_without_spectra": ratio_no_spectra,
        "time_pass_without_spectra": bool(ratio_no_spectra <= TIME_RATIO_TARGET),
        "time_ratio_all_stages": full["wall"] / (p["spectra"] + p["network"]),
    }


def print_record(key, record):
    """Table 2 form (rows = methods, then methods on the ROI; columns = shapes), means, times, targets."""
    verdict = {True: "PASS", False: "FAIL"}
    per_item, mean, labels = record["per_item"], record["mean"], record["labels"]
    cycles = "bbox_all" not in next(iter(mean.values()))
    all_key, roi_key = ("all", "roi") if cycles else ("bbox_all", "bbox_roi")
    if cycles:
        # one column per start pose: the mean of its 2-cycles
        starts = sorted({int(c.split("->")[0]) for c in next(iter(per_item.values()))})
        columns = [f"P{a + 1}" for a in starts]

        def cell(row, n, column):
            values = [v[column] for c, v in per_item[row].items() if int(c.split("->")[0]) == starts[n]]
            return float(np.mean(values))

        print(f"\n{key}: mean 2-cycle error (%, bbox diagonal of the start pose), by start pose P1..P10 "
              "(mean of its cycles)")
    else:
        names = list(next(iter(per_item.values())))
        short = dict(zip(record["shapes"][1:], record["columns"] or [], strict=False))
        columns = [short.get(name, name.replace("cactus", "C").replace("cat", "C")) for name in names]

        def cell(row, n, column):
            return per_item[row][names[n]][column]

        print(f"\n{key}: mean error of shape i -> reference (%, bbox diagonal of the reference), by shape")
    width = 7

    def num(value, w, digits):
        return f"{'-':>{w}}" if value is None else f"{value:>{w}.{digits}f}"

    print(f"{'':<30}" + "".join(f"{c:>{width}}" for c in columns) + f"{'mean':>{width + 1}}")
    for suffix, column in (("", all_key), (" ROI", roi_key)):
        for row in per_item:
            line = f"{labels[row] + suffix:<30}" + "".join(num(cell(row, n, column), width, 3)
                                                            for n in range(len(columns)))
            print(line + num(mean[row][column], width + 1, 3))
    if not cycles:
        if record.get("roi_mean_leaves_out"):
            print(f"(no ROI truth rows, left out of the ROI mean: {', '.join(record['roi_mean_leaves_out'])})")
        print(f"\n{key}: means / sqrt(area of the reference)")
        print(f"{'':<30}{'all':>9}{'ROI':>9}")
        for row in per_item:
            print(f"{labels[row]:<30}{num(mean[row]['area_all'], 9, 4)}{num(mean[row]['area_roi'], 9, 4)}")
        print(f"{key}: per instance / sqrt(area), all | ROI")
        print(f"{'':<30}" + "".join(f"{c:>15}" for c in columns))
        for row in per_item:
            print(f"{labels[row]:<30}" + "".join(
                num(cell(row, n, "area_all"), 7, 4) + " " + num(cell(row, n, "area_roi"), 7, 4)
                for n in range(len(columns))))
    load_start, load_end = (" ".join(f"{x:.2f}" for x in record[k]) for k in ("load_start", "load_end"))
    print(f"\n{key}: {record['wall_seconds']:.0f} s in all; load average {load_start} at the start, "
          f"{load_end} at the end")
    print(f"{key}: wall seconds (ours: refine_collection and the row's vertex maps, spectra included; pairwise "
          "row = spectra + pairwise stage; groupwise = the same call with last_stage='groupwise' where it ran "
          "alone (camel), else the full call. pyFM: its spectra + its refinement)")
    for row, sec in record["seconds"].items():
        print(f"  {labels[row]:<28}{sec:>8.1f}")
    t = record["timings_ours"]
    print("  ours by stage: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    if record["timings_groupwise_alone"]:
        print("  ours, groupwise alone, by stage: " + ", ".join(
            f"{k} {v:.1f}" for k, v in record["timings_groupwise_alone"].items() if k != "same_maps_as_full_call"))
    print("  pyFM by stage: " + ", ".join(f"{k} {v:.1f}" for k, v in record["timings_pyfm"].items()))
    lmh = [s["lmh"] for s in record["lmh"] if isinstance(s, dict) and s.get("lmh")]
    if lmh:
        def span(field, fmt):
            return f"{min(s[field] for s in lmh):{fmt}}..{max(s[field] for s in lmh):{fmt}}"

        print(f"  LMH weights per shape (unit area): mu {span('mu', '.3g')}, eta {span('eta', '.3g')}, mean ROI mass "
              f"{span('mean_roi_mass', '.3f')}, K' {span('k', 'd')}, max |Phi^T A Psi| {span('ortho_residual', '.1e')}")
    for w in record["warnings"]:
        print(f"  warning: {w}")
    if record.get("pyfm_error"):
        print(f"  pyFM consistent ZoomOut raised: {record['pyfm_error']}")
    if record.get("failed"):
        for name, reason in record["failed"].items():
            print(f"  not refined: {name}: {reason}")
    tg = record["targets"]
    print()
    if "roi_pairwise_bound" in tg:
        r, g, p = (mean[s] for s in ("roi", "groupwise", "pairwise"))
        bound = tg["roi_pairwise_bound"]
        rule = ("pairwise (below 0.005)" if p["area_roi"] is not None and p["area_roi"] < PARTIAL_ROI_FLOOR
                else f"{PARTIAL_ROI_RATIO} x pairwise")
        print(f"target {key}: roi ROI error {num(r['area_roi'], 0, 4)} <= {rule} = {num(bound, 0, 4)} : "
              f"{verdict[tg['roi_within_pairwise_bound_on_roi']]}")
        print(f"target {key}: roi ROI error {num(r['area_roi'], 0, 5)} < groupwise {num(g['area_roi'], 0, 5)} : "
              f"{verdict[tg['roi_below_groupwise_on_roi']]}")
        if tg["roi_below_placed_alone_on_roi"] is not None:
            print(f"target {key}: roi ROI error {num(r['area_roi'], 0, 5)} < pairwise + placed alone "
                  f"{num(mean['placed_alone']['area_roi'], 0, 5)} : {verdict[tg['roi_below_placed_alone_on_roi']]}")
        print(f"target {key}: roi all-vertex error {r['area_all']:.4f} <= pairwise {p['area_all']:.4f} : "
              f"{verdict[tg['roi_all_within_pairwise']]}")
        print(f"target {key}: groupwise all-vertex error {g['area_all']:.4f} <= pairwise {p['area_all']:.4f} : "
              f"{verdict[tg['groupwise_all_within_pairwise']]}")
    elif tg.get("pyfm_failed"):
        print(f"target {key}: not judged, pyFM raised")
    elif cycles:
        print(f"target {key}: groupwise cycle error {mean['groupwise']['all']:.3f} <= pyFM consistent ZoomOut "
              f"{mean['pyfm_czo']['all']:.3f} : {verdict[tg['groupwise_cycle_below_pyfm']]}")
        print(f"target {key}: time ours (groupwise alone: refine_collection + its vertex maps, spectra incl.) / pyFM "
              f"(spectra + consistent ZoomOut) = {tg['time_ratio']:.3f} <= {TIME_RATIO_TARGET:.3f} : "
              f"{verdict[tg['time_pass']]}")
        print(f"target {key}: time without spectra on both sides = {tg['time_ratio_without_spectra']:.3f} <= "
              f"{TIME_RATIO_TARGET:.3f} : {verdict[tg['time_pass_without_spectra']]}")
        print(f"  (for reference: all stages, roi maps included, / pyFM = {tg['time_ratio_all_stages']:.3f})")
    if "roi_all_bound" in tg:
        r, p = mean["roi"], mean["pairwise"]
        print(f"target {key}: roi ROI error {r['area_roi']:.4f} < pairwise {p['area_roi']:.4f} : "
              f"{verdict[tg['roi_below_pairwise_on_roi']]}")
        print(f"target {key}: roi all-vertex error {r['area_all']:.4f} <= 1.05 x groupwise + 0.002 = "
              f"{tg['roi_all_bound']:.4f} : {verdict[tg['roi_all_within_groupwise_slack']]}")


def _versions():
    out = {"numpy": np.__version__, "cpu_count": os.cpu_count()}
    for package in ("pyfmaps", "scipy"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            out[package] = None
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = Path(os.environ.get("ROIFMAP_DATA", DEFAULT_DATA_DIR))
    parser.add_argument("--data", "--data-dir", type=Path, default=default_data,
                        help="the shared data folder (default: $ROIFMAP_DATA or ../shared/data)")
    parser.add_argument("--only", choices=COLLECTIONS, help="run one collection")
    parser.add_argument("--shapes", type=int, help="cactus and cats: first N shapes, reference included "
                        "(default 10 cactus poses, all 11 cats); the camel's 30 maps fix its 10 poses, the partial "
                        "collections are fixed too (PFARM: the full shape and 5 cuts; demo-partial: 5 shapes)")
    parser.add_argument("--quick", action="store_true",
                        help=f"{QUICK_SHAPES} shapes for cactus and cats, no pyFM pairwise row, every "
                        f"{QUICK_EVERY}th vertex / truth row scored, in every collection (a smoke run: targets are "
                        "indicative)")
    parser.add_argument("--geodesic", choices=("graph", "heat"), default="graph",
                        help="geodesics of core.evaluate for every row (graph = edge-graph Dijkstra, as the data "
                        "README's pyFM figures)")
    parser.add_argument("--json", type=Path, help="also write every figure to this JSON file")
    args = parser.parse_args(argv)
    if args.shapes is not None and args.shapes < 2:
        parser.error("--shapes needs at least 2 (a reference and one instance)")
    versions = _versions()
    if versions["pyfmaps"] is None:
        print("skipped: pyFM (pip package pyfmaps) is not installed; it is the reference of this bench")
        return 0
    every = QUICK_EVERY if args.quick else 1
    n_cactus = args.shapes or (QUICK_SHAPES if args.quick else 10)
    n_cats = args.shapes or (QUICK_SHAPES if args.quick else 11)
    loaders = {
        "camel": lambda: load_camel(args.data),
        "cactus": lambda: load_cactus(args.data, n_cactus),
        "cats": lambda: load_cats(args.data, n_cats),
        "pfarm-13-2": lambda: load_pfarm(args.data, "13-2"),
        "pfarm-SPRING0028": lambda: load_pfarm(args.data, "SPRING0028"),
        "demo-partial": load_demo_partial,
    }
    load_start = os.getloadavg()
    print(f"collection bench: data {args.data}; geodesics {args.geodesic}; pyFM {versions['pyfmaps']}; "
          f"{os.cpu_count()} CPUs; load average {' '.join(f'{x:.2f}' for x in load_start)}", flush=True)
    t_start = time.perf_counter()
    records = {}
    for key, load in loaders.items():
        if args.only and key != args.only:
            continue
        col = load()
        if col is None:
            print(f"\nskipped: {key} not found under {args.data} (pass --data or set ROIFMAP_DATA)")
            continue
        records[key] = run_collection(col, args.geodesic, every, with_pyfm_pairwise=key == "camel" and not args.quick)
        print_record(key, records[key])
    wall = time.perf_counter() - t_start
    load_end = os.getloadavg()
    print(f"\ntotal wall time {wall:.0f} s; load average at the end {' '.join(f'{x:.2f}' for x in load_end)}")
    if args.json:
        out = {
            "pyfm_settings": {"k_init": PYFM_K_INIT, "k_final": PYFM_K_FINAL, "step": PYFM_STEP,
                              "subsample": PYFM_SUBSAMPLE, "cclb_ratio": PYFM_CCLB_RATIO, "weights": "icsm",
                              "isometric": True, "eigenpairs": PYFM_K_FINAL, "laplacian": "intrinsic"},
            "geodesic": args.geodesic,
            "quick": args.quick,
            "environment": {**versions, "load_start": list(load_start), "load_end": list(load_end)},
            "collections": records,
            "wall_seconds": wall,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
