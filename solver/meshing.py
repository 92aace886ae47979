"""A triangle mesh from oriented points: naive surface nets on a signed distance estimated from the points.

The signed distance at x is the weighted mean of the offsets from the tangent planes of x's nearest points p_k
(normals n_k, oriented outward: solver.normals),

    f(x) = Σ_k w_k n_k·(x - p_k) / Σ_k w_k,   w_k = exp(-|x - p_k|² / h²),

over the NEIGHBORS nearest points whose normals face the nearest one's way (n_k·n_0 > 0: on a thin part, the far
side's points do not pull the near side in), h the grid's cell size: CELL_SPACINGS x the points' sample spacing
(the median distance to the nearest other point; on a random sampling that leaves no cell of the surface without
a point near it, and the mesh gets about 1.7 vertices per point). f is
evaluated only at grid nodes within BAND cells of a point (a sparse band, so the cost grows with the surface,
not with its bounding box).

Surface nets (Gibson 1998): every grid cell whose eight corners are in the band and whose signs differ gets one
vertex, at the mean of the zero crossings on its edges; every grid edge with a sign change gets a quad joining
the four cells around it, split along its shorter diagonal and oriented so that its normal points from f < 0 to
f > 0 (outward). The vertices are then moved onto the zero set, x ← x - f(x) n̄(x) (n̄ the weighted mean normal),
PROJECTIONS times, and faces with a corner farther than TRIM_CELLS cells from every point are dropped: where the
data stops (a cropped or occluded part) the mesh stops within that distance instead of closing the hole with a
surface nothing saw.

Measured on random samplings of a unit sphere (8000 points, 0 or 0.5 % noise, 4 seeds): nearly closed (0-20
boundary edges of about 40 000, none on more than two faces), the vertices 0.0007 (clean) / 0.0024 (noisy) from
the sphere on average, the volume within 0.2 %; with a cap cut off (about 10 400 points), the mesh ends 3.8
nearest-point distances beyond the data's edge (2 cells), and a trim at 1.5 cells instead opens holes in the
sampled part (94-227 boundary vertices there against 0-11). With BAND 2 the closed sphere had holes of a few cells
(6-18 boundary edges). The one-sided trim (ONE_SIDED) takes off what the grid adds beyond a thin part's tip.
"""
from __future__ import annotations

import numpy as np

from .grid import cell_keys, first_of_each
from .spatial import KDTree, query_workers
from .target import thin

NEIGHBORS = 8
"""Points in each signed-distance estimate."""
BAND = 3
"""Grid nodes within this many cells (Chebyshev, around each point's cell) carry a signed distance."""
PROJECTIONS = 2
"""Steps of x ← x - f(x) n̄(x) that move the nets' vertices onto the zero set."""
TRIM_CELLS = 2.0
"""Faces with a corner farther than this many cells from every point are dropped ..."""
ONE_SIDED_CELLS = 1.0
ONE_SIDED = 0.8
"""... and those with a corner farther than ONE_SIDED_CELLS from every point whose nearest points all lie to one
side of it (one-sidedness, _support, over ONE_SIDED): beyond a thin part's tip or a data edge, not in a gap of
the sampling."""
CELL_SPACINGS = 2.0
"""The default cell size in sample spacings (sample_spacing)."""
MAX_POINTS = 100_000
"""Points beyond this many are thinned to it (an even random subset) before meshing: the band has about 9 grid
nodes per point, so time and memory stay bounded on dense inputs (measured on random samplings of a sphere, under
load: 20 000 points 1.25 s, 263 MB peak for the process; 200 000 and 1 000 000 points, meshed at 100 000, 6-7 s and
0.7-0.9 GB)."""
CHUNK = 100_000
"""Signed distances are evaluated this many query points at a time."""
MAX_CELLS = 2**20
"""The grid spans at most this many cells along an axis (its node keys, solver.grid.cell_keys, are int64: 2^60 nodes in
all)."""


class MeshingError(ValueError):
    """The points do not give a surface (too few, no extent, or no sign change of the signed distance)."""


def sample_spacing(points: np.ndarray, sample: int = 2000) -> float:
    """The median distance from a point to its nearest other point, over up to `sample` points spread evenly."""
    step = max(1, len(points) // sample)
    d, _ = KDTree(points).query(points[::step], k=2)
    return float(np.median(d[:, 1]))


def signed_distance(x: np.ndarray, points: np.ndarray, normals: np.ndarray, tree: KDTree, h: float,
                    neighbors: int = NEIGHBORS):
    """(f (Q,), mean normal (Q, 3), nearest distance (Q,)) at the query points x (Q, 3); see the module's f.
    Evaluated CHUNK queries at a time (the neighbours' arrays are Q x NEIGHBORS x 3)."""
    if len(x) > CHUNK:
        parts = [signed_distance(x[i:i + CHUNK], points, normals, tree, h, neighbors)
                 for i in range(0, len(x), CHUNK)]
        return tuple(np.concatenate(p) for p in zip(*parts))
    k = int(min(neighbors, len(points)))
    dist, idx = tree.query(x, k=k, workers=query_workers(len(x)))
    dist, idx = dist.reshape(len(x), k), idx.reshape(len(x), k)
    n = normals[idx]                                                         # (Q, k, 3)
    same_side = np.einsum("qkd,qd->qk", n, n[:, 0]) > 0.0
    w = np.exp(-(dist / h) ** 2) * same_side + 1e-300 * same_side           # the nearest point always counts
    w = w / w.sum(axis=1, keepdims=True)
    offsets = np.einsum("qkd,qkd->qk", n, x[:, None, :] - points[idx])
    f = np.einsum("qk,qk->q", w, offsets)
    mean_normal = np.einsum("qk,qkd->qd", w, n)
    mean_normal /= np.maximum(np.linalg.norm(mean_normal, axis=1, keepdims=True), 1e-300)
    return f, mean_normal, dist[:, 0]


def _support(x: np.ndarray, points: np.ndarray, normals: np.ndarray, tree: KDTree, h: float,
             neighbors: int = NEIGHBORS):
    """(nearest distance (Q,), one-sidedness (Q,)) of the query points x (Q, 3): the tangential offset of x from the
    mean of its nearest points over their mean distance (about 0.4 inside a sampling, near 1 beyond its edge or tip)."""
    k = int(min(neighbors, len(points)))
    dist, idx = tree.query(x, k=k, workers=query_workers(len(x)))
    dist, idx = dist.reshape(len(x), k), idx.reshape(len(x), k)
    n = normals[idx].sum(axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    r = x - points[idx].mean(axis=1)
    tangential = r - np.einsum("qd,qd->q", r, n)[:, None] * n
    return dist[:, 0], np.linalg.norm(tangential, axis=1) / np.maximum(dist.mean(axis=1), 1e-300)


def _sorted_unique(keys: np.ndarray) -> np.ndarray:
    """The distinct values of `keys`, sorted (a sort and a mask: faster than np.unique's hashing here)."""
    keys = np.sort(keys)
    return keys[np.concatenate([[True], keys[1:] != keys[:-1]])] if len(keys) else keys


def _lookup(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Index of each of `keys` in `sorted_keys`, -1 where absent."""
    pos = np.searchsorted(sorted_keys, keys)
    pos = np.minimum(pos, len(sorted_keys) - 1)
    return np.where(sorted_keys[pos] == keys, pos, -1)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])            # (8, 3)
_CELL_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                        if np.abs(_CORNERS[a] - _CORNERS[b]).sum() == 1])                   # (12, 2)
# the four cells around a grid edge along axis a from node u, in the order that turns about +a
# (the plane's axes (b, c) with e_b x e_c = e_a)
_AROUND = {a: np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) for a in range(3)}
_PLANE_AXES = {0: (1, 2), 1: (2, 0), 2: (0, 1)}


def mesh_from_points(points: np.ndarray, normals: np.ndarray, cell: float | None = None,
                     max_points: int = MAX_POINTS):
    """(vertices (V, 3), faces (F, 3) int64) of a mesh through the points (N, 3) with outward normals (N, 3).

    cell: the grid's cell size (default: CELL_SPACINGS x the points' sample_spacing). The mesh has about as many
    vertices as the surface has cells of that size. Normals are scaled to unit length; points with a zero normal
    and repeated points are left out. Over max_points points, an even random subset of that many is meshed
    (solver.target.thin). Raises MeshingError on points or normals that are not (N, 3) and finite, a cell that is
    not a positive number, a grid too large to index (cell x 2^20 smaller than the points' extent), and when no
    surface is found."""
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise MeshingError(f"points and normals must both be (N, 3); got {points.shape} and {normals.shape}")
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        raise MeshingError("points and normals must be finite")
    length = np.linalg.norm(normals, axis=1)
    usable = length > 0.0
    points, normals = points[usable], normals[usable] / length[usable, None]
    first = first_of_each(points)                                        # repeated points: the first of each
    points, normals = points[first], normals[first]
    keep = thin(len(points), max_points)
    points, normals = points[keep], normals[keep]
    if len(points) < 4:
        raise MeshingError(f"a mesh needs at least 4 distinct points with a normal, got {len(points)}")
    h = float(cell) if cell is not None else CELL_SPACINGS * sample_spacing(points)
    if not np.isfinite(h) or h <= 0.0:
        raise MeshingError(f"the cell size must be a positive number, got {h!r}")
    extent = float(np.ptp(points, axis=0).max())
    if extent / h > MAX_CELLS:
        raise MeshingError(f"the points span {extent / h:.3g} cells of {h:.3g}, over {MAX_CELLS} along an axis: "
                           "a far outlier, or a cell too small for the extent")
    tree = KDTree(points)
    origin = points.min(axis=0) - (BAND + 1) * h
    dims = (np.ceil((points.max(axis=0) - origin) / h).astype(np.int64) + BAND + 2)

    # the band: grid nodes around every point's cell
    cells = _sorted_unique(cell_keys(np.floor((points - origin) / h).astype(np.int64), dims))
    cell = np.stack(np.unravel_index(cells, tuple(dims)), axis=1)
    offsets = np.stack(np.meshgrid(*[np.arange(-BAND + 1, BAND + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    band = _sorted_unique(cell_keys(cell[:, None, :] + offsets[None], dims).ravel())
    ijk = np.stack(np.unravel_index(band, tuple(dims)), axis=1)
    value, _, _ = signed_distance(origin + ijk * h, points, normals, tree, h)

    # cells: all eight corners in the band, and a sign change
    corner = _lookup(band, cell_keys(ijk[:, None, :] + _CORNERS[None], dims))                  # (B, 8)
    full = (corner >= 0).all(axis=1)
    cells, corner = np.flatnonzero(full), corner[full]
    inside = value[corner] < 0.0
    crossing = inside.any(axis=1) & ~inside.all(axis=1)
    cells, corner = cells[crossing], corner[crossing]
    if len(cells) == 0:
        raise MeshingError("the signed distance has no zero crossing: no surface was found")
    # each cell's vertex: the mean of the zero crossings on its edges
    fa, fb = value[corner[:, _CELL_EDGES[:, 0]]], value[corner[:, _CELL_EDGES[:, 1]]]     # (C, 12)
    change = (fa < 0.0) != (fb < 0.0)
    t = np.where(change, fa / np.where(change, fa - fb, 1.0), 0.0)
    pa, pb = _CORNERS[_CELL_EDGES[:, 0]], _CORNERS[_CELL_EDGES[:, 1]]                     # (12, 3)
    local = pa[None] + t[..., None] * (pb - pa)[None]                                       # (C, 12, 3)
    local = (local * change[..., None]).sum(axis=1) / change.sum(axis=1, keepdims=True)
    vertices = origin + (ijk[cells] + local) * h
    vertex_keys = band[cells]                                   # sorted: band is, and cells keeps its order

    # faces: a quad for every band edge with a sign change whose four cells have vertices
    faces = []
    for a in range(3):
        step = np.zeros(3, dtype=np.int64)
        step[a] = 1
        other = _lookup(band, cell_keys(ijk + step, dims))
        has = other >= 0
        u = np.flatnonzero(has)
        v = other[has]
        change = (value[u] < 0.0) != (value[v] < 0.0)
        u, v = u[change], v[change]
        b, c = _PLANE_AXES[a]
        around = np.zeros((4, 3), dtype=np.int64)
        around[:, b] = _AROUND[a][:, 0] - 1
        around[:, c] = _AROUND[a][:, 1] - 1
        quad = _lookup(vertex_keys, cell_keys(ijk[u][:, None, :] + around[None], dims))         # (E, 4)
        ok = (quad >= 0).all(axis=1)
        quad, outward = quad[ok], value[u][ok] < 0.0              # inside at u: the normal points along +a
        quad = np.where(outward[:, None], quad, quad[:, ::-1])
        d02 = np.linalg.norm(vertices[quad[:, 0]] - vertices[quad[:, 2]], axis=1)
        d13 = np.linalg.norm(vertices[quad[:, 1]] - vertices[quad[:, 3]], axis=1)
        split02 = d02 <= d13
        first = np.where(split02[:, None], quad[:, [0, 1, 2]], quad[:, [0, 1, 3]])
        second = np.where(split02[:, None], quad[:, [0, 2, 3]], quad[:, [1, 2, 3]])
        faces += [first, second]
    faces = np.concatenate(faces).astype(np.int64)
    if len(faces) == 0:
        raise MeshingError("no face was found: the points are too sparse for the cell size")

    for _ in range(PROJECTIONS):
        f, n, _ = signed_distance(vertices, points, normals, tree, h)
        vertices = vertices - f[:, None] * n
    near, side = _support(vertices, points, normals, tree, h)
    supported = (near <= TRIM_CELLS * h) & ((near <= ONE_SIDED_CELLS * h) | (side <= ONE_SIDED))
    keep = supported[faces].all(axis=1)
    faces = faces[keep]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    renumber = np.cumsum(used) - 1
    if not used.any():
        raise MeshingError("every face lies away from the points")
    return vertices[used], renumber[faces]
