"""The refinement reference of issue 16: pyFM's dense ZoomOut fed our initial functional map, and the per-edge
comparison of our refined maps against it.

Both refinements then start from the same functional map in the same bases (our spectra), so the comparison
measures the refinement alone, apart from the initial map and the Laplacian.
"""

import numpy as np
import scipy.sparse as sp

# an error this small (/ sqrt(area)) counts as exact: on a mesh of 5k vertices it is about 1/300 of an edge length
EXACT_ERROR = 1e-4
MEDIAN_RATIO_TARGET = 1.0
EDGE_RATIO_TARGET = 1.1
EDGE_SHARE_TARGET = 0.9


def pyfm_dense_zoomout(fm_ab, spec_a, spec_b, k_final, step):
    """x_ab (n_a,) vertex ids on b: pyFM's ZoomOut on every vertex (`zoomout_refine`, mass-weighted pull-back) from
    fm_ab (k, k), our functional map a -> b, to size k_final; spec_a, spec_b our spectra (core.spectra.Spectrum).

    pyFM's FM_12 maps functions on its mesh1 to its mesh2, and its vertex map goes mesh2 -> mesh1: the map a -> b
    is the pull-back fm_ba = fm_ab.T with mesh1 = b and mesh2 = a.
    """
    from pyFM.refine.zoomout import zoomout_refine
    from pyFM.spectral import FM_to_p2p

    fm_ba = fm_ab.T
    k0 = fm_ba.shape[0]
    if (k_final - k0) % step:
        raise ValueError(f"ZoomOut {k0} -> {k_final} is not a whole number of steps of {step}")
    evecs_a, evecs_b = spec_a.evecs[:, :k_final], spec_b.evecs[:, :k_final]
    fm = zoomout_refine(fm_ba, evecs_b, evecs_a, nit=(k_final - k0) // step, step=step, A2=sp.diags(spec_a.mass))
    return FM_to_p2p(fm, evecs_b, evecs_a)


def edge_ratios(ours, dense):
    """(m,) ratios (ours + EXACT_ERROR) / (dense + EXACT_ERROR) of per-edge mean errors (m,) each."""
    return (np.asarray(ours) + EXACT_ERROR) / (np.asarray(dense) + EXACT_ERROR)


def refinement_targets(ours, dense):
    """Issue 16's targets on per-edge errors: the median edge's ratio <= 1 and >= 90 % of edges within 1.1x."""
    ratios = edge_ratios(ours, dense)
    median = float(np.median(ratios))
    share = float(np.mean(ratios <= EDGE_RATIO_TARGET))
    return {
        "edges": int(len(ratios)),
        "median_ratio": median,
        "median_pass": bool(median <= MEDIAN_RATIO_TARGET),
        "share_within_1.1": share,
        "share_pass": bool(share >= EDGE_SHARE_TARGET),
        "worst_ratio": float(ratios.max()),
        "mean_ours": float(np.mean(ours)),
        "mean_dense": float(np.mean(dense)),
        "exact_error": EXACT_ERROR,
    }


def print_refinement_targets(label, t):
    verdict = {True: "PASS", False: "FAIL"}
    print(f"refinement vs pyFM dense ZoomOut from our initial map, {label} ({t['edges']} edges; mean error ours "
          f"{t['mean_ours']:.4f}, dense {t['mean_dense']:.4f}; ratio (ours + {EXACT_ERROR:g}) / (dense + "
          f"{EXACT_ERROR:g})):")
    print(f"  median edge ratio {t['median_ratio']:.3f} <= {MEDIAN_RATIO_TARGET:.1f} : {verdict[t['median_pass']]}; "
          f"edges within {EDGE_RATIO_TARGET}x {t['share_within_1.1']:.0%} >= {EDGE_SHARE_TARGET:.0%} : "
          f"{verdict[t['share_pass']]}; worst {t['worst_ratio']:.2f}")
