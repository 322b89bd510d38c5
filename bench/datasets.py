"""Readers for the shared benchmark collections in `/work/shared/data` (see its README).

The data is academic-use: it is read in place, never copied into the repository. Every bench takes the
data folder as a parameter (default `../shared/data` next to the repository root) and, when the folder
is absent, prints why and exits with status 0 ("skipped") so that a machine without the data still runs.

Index conventions of the files (all returned 0-based here):
- OFF faces are 0-based;
- `.vts` correspondence files are 1-based (row k of A.vts matches row k of B.vts);
- `.map` files (PFARM, camel) are 0-based, one line per vertex of the source shape.
"""

import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DATA_DIR = REPO_ROOT.parent / "shared" / "data"


class DataFileError(ValueError):
    """A data file is malformed; the message names the file and the problem."""


def read_off(path):
    """Read a triangle mesh from an OFF file.

    Polygons with more than 3 corners are split into triangle fans.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64, 0-based
    """
    path = Path(path)
    # Comments may follow '#' anywhere; the header may be "OFF" alone or "OFF nv nf ne".
    tokens = []
    for line in path.read_text().splitlines():
        tokens.extend(line.split("#", 1)[0].split())
    if not tokens or tokens[0] != "OFF":
        raise DataFileError(f"{path}: not an OFF file (missing OFF header)")
    try:
        n_vertices, n_faces = int(tokens[1]), int(tokens[2])
        pos = 4
        vertices = np.array(tokens[pos : pos + 3 * n_vertices], dtype=np.float64).reshape(n_vertices, 3)
        pos += 3 * n_vertices
        triangles = []
        for _ in range(n_faces):
            n_corners = int(tokens[pos])
            corners = [int(t) for t in tokens[pos + 1 : pos + 1 + n_corners]]
            if len(corners) != n_corners or n_corners < 3:
                raise DataFileError(f"{path}: truncated or degenerate face list")
            triangles.extend((corners[0], corners[i], corners[i + 1]) for i in range(1, n_corners - 1))
            pos += 1 + n_corners
    except (IndexError, ValueError) as err:
        if isinstance(err, DataFileError):
            raise
        raise DataFileError(f"{path}: malformed OFF body ({err})") from err
    faces = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise DataFileError(f"{path}: face index out of range [0, {n_vertices})")
    return vertices, faces


def _read_index_column(path, base):
    path = Path(path)
    try:
        values = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as err:
        raise DataFileError(f"{path}: expected one integer per line ({err})") from err
    if values.ndim != 1:
        raise DataFileError(f"{path}: expected one integer per line, got {values.shape[1]} columns")
    values = values - base
    if values.size and values.min() < 0:
        raise DataFileError(f"{path}: index below {base}, the file is not {base}-based")
    return values


def read_vts(path):
    """Read a 1-based `.vts` correspondence file. Returns `(n_rows,) int64`, 0-based vertex ids."""
    return _read_index_column(path, base=1)


def read_map(path):
    """Read a 0-based `.map` vertex map. Returns `(N_source,) int64`: the target vertex of each vertex."""
    return _read_index_column(path, base=0)


def skip_if_missing(folder, what):
    """Exit with status 0 and a "skipped" message when `folder` does not exist."""
    folder = Path(folder)
    if not folder.is_dir():
        print(f"skipped: {what} not found at {folder} (pass --data-dir to point at the shared data)")
        sys.exit(0)
    return folder


def faust_pairs(faust_dir, first=10, id_range=(80, 99)):
    """The first `first` pairs of `test_pairs.txt` whose two shape ids lie in `id_range` (inclusive).

    Returns a list of `(name_a, name_b)`, e.g. `("tr_reg_080", "tr_reg_085")`, in file order.
    """
    path = Path(faust_dir) / "test_pairs.txt"
    lo, hi = id_range
    pairs = []
    for line in path.read_text().splitlines():
        names = line.split()
        if not names:
            continue
        if len(names) != 2:
            raise DataFileError(f"{path}: expected two shape names per line, got {line!r}")
        ids = [int(name.rsplit("_", 1)[-1]) for name in names]
        if all(lo <= i <= hi for i in ids):
            pairs.append((names[0], names[1]))
        if len(pairs) == first:
            break
    return pairs


def load_faust_shape(faust_dir, name):
    """One shape of `faust_5k` (or `tosca_5k`): `(vertices (N,3), faces (F,3), truth_rows (5000,))`.

    `truth_rows[k]` is the 0-based vertex of this shape on ground-truth row k; rows match across shapes.
    """
    faust_dir = Path(faust_dir)
    vertices, faces = read_off(faust_dir / f"{name}.off")
    truth_rows = read_vts(faust_dir / "corres" / f"{name}.vts")
    if truth_rows.max() >= len(vertices):
        raise DataFileError(f"{name}.vts: vertex id {truth_rows.max() + 1} beyond {len(vertices)} vertices")
    return vertices, faces, truth_rows


PFARM_FULL = "smpl-base-neutro"


def pfarm_cuts(pfarm_dir):
    """The partial shapes of `pfarm_partial`: a list of `(cut, subject)`, e.g. `(1, "13-2")`, sorted by subject, cut.

    Shape `cut-{cut}--{subject}.off` is matched to the full shape `PFARM_FULL` by its `.map` file.
    """
    cuts = []
    for path in (Path(pfarm_dir) / "shapes").glob("cut-*--*.off"):
        cut, subject = path.stem[len("cut-") :].split("--", 1)
        cuts.append((int(cut), subject))
    return sorted(cuts, key=lambda c: (c[1], c[0]))


def load_pfarm_cut(pfarm_dir, cut, subject, n_full):
    """One partial shape of `pfarm_partial`: `(vertices (N,3), faces (F,3), truth (N,))`.

    `truth[q]` is the 0-based vertex of the full shape (`n_full` vertices) matched to vertex q of the part.
    """
    pfarm_dir = Path(pfarm_dir)
    name = f"cut-{cut}--{subject}"
    vertices, faces = read_off(pfarm_dir / "shapes" / f"{name}.off")
    truth = read_map(pfarm_dir / "maps" / f"{name}_{PFARM_FULL}.map")
    if len(truth) != len(vertices):
        raise DataFileError(f"{name}_{PFARM_FULL}.map: {len(truth)} rows for {len(vertices)} vertices of {name}")
    if truth.max() >= n_full:
        raise DataFileError(f"{name}_{PFARM_FULL}.map: vertex id {truth.max()} beyond {n_full} full-shape vertices")
    return vertices, faces, truth


def read_ply(path):
    """Read a triangle mesh from an ASCII PLY file (x, y, z first among the vertex properties).

    Polygons with more than 3 corners are split into triangle fans; binary PLY raises DataFileError.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64, 0-based
    """
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or lines[0].strip() != "ply":
        raise DataFileError(f"{path}: not a PLY file (missing ply header)")
    counts, vertex_props, element = {}, [], None
    try:
        end = next(i for i, line in enumerate(lines) if line.strip() == "end_header")
    except StopIteration as err:
        raise DataFileError(f"{path}: no end_header line") from err
    for line in lines[1:end]:
        words = line.split()
        if words[:1] == ["format"] and words[1:2] != ["ascii"]:
            raise DataFileError(f"{path}: only ASCII PLY is read, got format {' '.join(words[1:])}")
        if words[:1] == ["element"]:
            element = words[1]
            counts[element] = int(words[2])
        elif words[:1] == ["property"] and element == "vertex":
            vertex_props.append(words[-1])
    if vertex_props[:3] != ["x", "y", "z"] or "face" not in counts:
        raise DataFileError(f"{path}: expected vertex properties x y z first and a face element")
    n_vertices, n_faces = counts["vertex"], counts["face"]
    body = lines[end + 1 :]
    try:
        vertices = np.array([body[i].split()[:3] for i in range(n_vertices)], dtype=np.float64)
        triangles = []
        for line in body[n_vertices : n_vertices + n_faces]:
            words = [int(w) for w in line.split()]
            corners = words[1 : 1 + words[0]]
            if len(corners) != words[0] or words[0] < 3:
                raise DataFileError(f"{path}: truncated or degenerate face list")
            triangles.extend((corners[0], corners[i], corners[i + 1]) for i in range(1, len(corners) - 1))
    except (IndexError, ValueError) as err:
        if isinstance(err, DataFileError):
            raise
        raise DataFileError(f"{path}: malformed PLY body ({err})") from err
    faces = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise DataFileError(f"{path}: face index out of range [0, {n_vertices})")
    return vertices, faces


def numbered_shapes(folder, prefix, suffix):
    """Names `{prefix}{k}` of the files `{prefix}{k}{suffix}` in `folder`, sorted by the number k
    (e.g. cactus0, cactus1, ..., cactus18; cat0, ..., cat10)."""
    numbers = []
    for path in Path(folder).glob(f"{prefix}*{suffix}"):
        digits = path.name[len(prefix) : len(path.name) - len(suffix)]
        if digits.isdigit():
            numbers.append(int(digits))
    return [f"{prefix}{k}" for k in sorted(numbers)]


def read_camel_maps(camel_dir, n_vertices):
    """The noisy maps of `camel_gallop/noisy_maps`: `{(a, b): (N_a,) int64}` with 0-based pose indices.

    File `A_to_B` (1-based pose numbers) holds one line per vertex of pose A, the 0-based vertex of pose B:
    the vertex map from pose A - 1 to pose B - 1 in 0-based indices. `n_vertices[i]` is the vertex count of
    0-based pose i, used to check each file.
    """
    maps = {}
    for path in sorted((Path(camel_dir) / "noisy_maps").glob("*_to_*")):
        a, b = (int(x) - 1 for x in path.name.split("_to_"))
        if not (0 <= a < len(n_vertices) and 0 <= b < len(n_vertices)):
            raise DataFileError(f"{path}: pose numbers outside 1..{len(n_vertices)}")
        p2p = read_map(path)
        if len(p2p) != n_vertices[a] or p2p.max() >= n_vertices[b]:
            raise DataFileError(
                f"{path}: expected {n_vertices[a]} rows (vertices of pose {a + 1}) with ids below {n_vertices[b]}"
            )
        maps[(a, b)] = p2p
    return maps
