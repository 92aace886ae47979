"""Bᵀ Q B and Bᵀ Q r of point-pair data terms from the point Jacobian's blocks (solver.energies.data).

Point u's Jacobian B_u (3, D M) is nonzero only at its blend nodes j_k: B_u = Σ_k L_uk at columns D j_k.., with the
local blocks L_uk (3, D) given by one vector per point and blend node (PointJacobian):

    rotation nodes, D = 6:  L = w [-[a]×  I],        a = R_k (v - g_k) the arm;
    affine nodes,  D = 12:  L = w [I ⊗ oᵀ  I],       o = v - g_k the rest offset.

Then Bᵀ Q B is the sum over points and blend-node pairs (k, l) of the D x D blocks L_ukᵀ Q_u L_ul at node pair
(j_k, j_l), computed into the node-pair pattern of the points (the pairs of nodes with non-zero weights at one point,
built by `node_pattern` in one pass) and returned as CSR with sorted indices.

The kernels use the zeros of L: a rotation block's column has 2 (ω) or 1 (t) non-zero rows, an affine block's
column 1, so a block of Bᵀ Q B costs 54 (D = 6) or 144 (D = 12) products instead of 108 and 432. Only the blocks on
and above the block diagonal are accumulated; the CSR takes the transposes below it. Every sum keeps the order of
the dense product over the non-zero terms (adding an exact zero changes nothing), so the results are those of
the dense blocks bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import sparse

ROTATION_DOF = 6
AFFINE_DOF = 12


@dataclass(frozen=True)
class PointJacobian:
    """The point Jacobian B (3U, D M) of U points, by its local blocks: vectors (U, K, 3) (the arms a for rotation
    nodes, dof 6; the rest offsets v - g for affine nodes, dof 12), the blend nodes (U, K) and weights (U, K)."""

    vectors: np.ndarray
    point_nodes: np.ndarray
    point_weights: np.ndarray
    dof: int

    def __post_init__(self) -> None:
        if self.dof not in (ROTATION_DOF, AFFINE_DOF):
            raise ValueError(f"unknowns per node must be {ROTATION_DOF} or {AFFINE_DOF}, not {self.dof}")
        object.__setattr__(self, "vectors", _f(self.vectors))
        object.__setattr__(self, "point_nodes", _i(self.point_nodes))
        object.__setattr__(self, "point_weights", _f(self.point_weights))

    def local(self) -> np.ndarray:
        """The dense local blocks L (U, K, 3, D) (for checks and `jacobian_matrix`; the kernels use their zeros)."""
        w = self.point_weights[:, :, None]
        out = np.zeros(self.point_weights.shape + (3, self.dof))
        if self.dof == ROTATION_DOF:
            for d in range(3):       # row d of -w [a]×: ω's column (d+1)%3 holds w a_{(d+2)%3}, (d+2)%3 -w a_{(d+1)%3}
                out[:, :, d, (d + 1) % 3] = w[..., 0] * self.vectors[:, :, (d + 2) % 3]
                out[:, :, d, (d + 2) % 3] = -w[..., 0] * self.vectors[:, :, (d + 1) % 3]
                out[:, :, d, 3 + d] = w[..., 0]
        else:
            for d in range(3):       # row d: A's columns 3d + e hold w o_e, t's column 9 + d holds w
                out[:, :, d, 3 * d:3 * d + 3] = w * self.vectors
                out[:, :, d, 9 + d] = w[..., 0]
        return out


def node_pattern(point_nodes, point_weights, num_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """The node pairs (j, l) that share a point, both with non-zero weight: (indptr (M+1,), neighbours (nb,)),
    row j's neighbours l sorted in neighbours[indptr[j]:indptr[j+1]]."""
    indptr, neighbours, *_ = _node_pattern(_i(point_nodes), _f(point_weights), int(num_nodes))
    return indptr, neighbours


def normal_matrix(jac: PointJacobian, q, num_nodes: int) -> sparse.csr_matrix:
    """Bᵀ Q B (D M, D M) CSR for the metrics Q (U, 3, 3)."""
    pattern = _node_pattern(jac.point_nodes, jac.point_weights, int(num_nodes))
    dof = jac.dof
    data, indices, rows = _assemble(jac.vectors, jac.point_nodes, jac.point_weights, _f(q), *pattern,
                                    dof == AFFINE_DOF)
    matrix = sparse.csr_matrix((data, indices, rows), shape=(dof * num_nodes, dof * num_nodes))
    matrix.has_sorted_indices = True
    return matrix


def gradient(jac: PointJacobian, qr, num_nodes: int) -> np.ndarray:
    """Bᵀ (Q r) (D M,) for Q r (U, 3)."""
    out = np.zeros(jac.dof * int(num_nodes))
    _gradient(jac.vectors, jac.point_nodes, jac.point_weights, _f(qr), jac.dof == AFFINE_DOF, out)
    return out


def apply_normal(jac: PointJacobian, q, x) -> np.ndarray:
    """(Bᵀ Q B) x (D M,) for x (D M,), without forming Bᵀ Q B."""
    out = np.zeros(len(x))
    _apply(jac.vectors, jac.point_nodes, jac.point_weights, _f(q), _f(x), jac.dof == AFFINE_DOF, out)
    return out


def normal_diagonal(jac: PointJacobian, q, num_nodes: int) -> np.ndarray:
    """diag(Bᵀ Q B) (D M,), a node listed twice by one point included (the cross terms of its two blocks)."""
    out = np.zeros(jac.dof * int(num_nodes))
    _diagonal(jac.vectors, jac.point_nodes, jac.point_weights, _f(q), jac.dof == AFFINE_DOF, out)
    return out


def jacobian_matrix(jac: PointJacobian, num_nodes: int) -> sparse.csr_matrix:
    """B (3U, D M) CSR: row 3u + d, column D j_k + c holds L[u, k, d, c] (summed when a node is listed twice)."""
    local = jac.local()
    u, k, _, dof = local.shape
    rows = np.broadcast_to(3 * np.arange(u)[:, None, None, None] + np.arange(3)[None, None, :, None], local.shape)
    cols = np.broadcast_to(dof * jac.point_nodes[:, :, None, None] + np.arange(dof), local.shape)
    return sparse.csr_matrix((local.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * u, dof * int(num_nodes)))


def _f(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _node_pattern(point_nodes, point_weights, num_nodes):
    """(indptr, neighbours, upper, start, incident): the pattern, where each row's part l >= j starts (upper (M,)),
    and the points at each node in increasing order, incident[start[j]:start[j+1]] (a point listing node j twice is
    there twice)."""
    n, k = point_nodes.shape
    start = np.zeros(num_nodes + 1, dtype=np.int64)             # the points at each node (non-zero weight)
    for u in range(n):
        for b in range(k):
            if point_weights[u, b] != 0.0:
                start[point_nodes[u, b] + 1] += 1
    for j in range(num_nodes):
        start[j + 1] += start[j]
    at = start[:-1].copy()
    incident = np.empty(start[num_nodes], dtype=np.int64)
    for u in range(n):
        for b in range(k):
            if point_weights[u, b] != 0.0:
                j = point_nodes[u, b]
                incident[at[j]] = u
                at[j] += 1
    indptr = np.zeros(num_nodes + 1, dtype=np.int64)
    upper = np.zeros(num_nodes, dtype=np.int64)
    neighbours = np.empty(start[num_nodes] * k, dtype=np.int64)
    marker = np.full(num_nodes, -1, dtype=np.int64)
    count = 0
    for j in range(num_nodes):
        first = count
        for s in range(start[j], start[j + 1]):
            u = incident[s]
            for b in range(k):
                l = point_nodes[u, b]
                if point_weights[u, b] != 0.0 and marker[l] != j:
                    marker[l] = j
                    neighbours[count] = l
                    count += 1
        for s in range(first + 1, count):                      # insertion sort: rows are short (tens of nodes),
            l = neighbours[s]                                    # and np.sort costs seconds to compile
            t = s
            while t > first and neighbours[t - 1] > l:
                neighbours[t] = neighbours[t - 1]
                t -= 1
            neighbours[t] = l
        indptr[j + 1] = count
        upper[j] = first
        while upper[j] < count and neighbours[upper[j]] < j:
            upper[j] += 1
    return indptr, neighbours[:count].copy(), upper, start, incident


@numba.njit(cache=True, nogil=True, inline="always")
def _slot(neighbours, lo, hi, l):
    """The position of l in the sorted neighbours[lo:hi] (where it is)."""
    hi -= 1
    while lo < hi:
        mid = (lo + hi) // 2
        if neighbours[mid] < l:
            lo = mid + 1
        else:
            hi = mid
    return lo


# Rotation blocks: with s = w a, column c < 3 (ω_c) of L has s_{c+2} at row c+1 negated and s_{c+1} at row c+2
# (indices mod 3), row c zero; column 3 + e (t_e) has w at row e. _ROW1/_ROW2: the two rows of ω_c in increasing
# order, the order of the dense product's sum.
_ROW1 = (1, 0, 0)
_ROW2 = (2, 2, 1)


@numba.njit(cache=True, nogil=True, inline="always")
def _block_columns(vectors, point_weights, u, b, affine, cols):
    """cols[b] (3, 2): rotation nodes, column c's two non-zero entries of L_ub's ω part, at rows _ROW1[c] and
    _ROW2[c]; affine nodes, cols[b, e, 0] = w o_e (the entries of A's columns)."""
    w = point_weights[u, b]
    a0 = vectors[u, b, 0]
    a1 = vectors[u, b, 1]
    a2 = vectors[u, b, 2]
    if affine:
        cols[b, 0, 0] = w * a0
        cols[b, 1, 0] = w * a1
        cols[b, 2, 0] = w * a2
    else:
        cols[b, 0, 0] = -w * a2                      # L[1, 0]
        cols[b, 0, 1] = w * a1                       # L[2, 0]
        cols[b, 1, 0] = w * a2                       # L[0, 1]
        cols[b, 1, 1] = -w * a0                      # L[2, 1]
        cols[b, 2, 0] = -w * a1                      # L[0, 2]
        cols[b, 2, 1] = w * a0                       # L[1, 2]


@numba.njit(cache=True, nogil=True, inline="always")
def _metric_times_block(q, u, w, affine, cols, b, ql):
    """ql[b] (3, D) = Q_u L_ub."""
    if affine:
        for d in range(3):
            for e in range(3):                                  # column 3 e + f: L[e, .] = w o_f
                qde = q[u, d, e]
                for f in range(3):
                    ql[b, d, 3 * e + f] = qde * cols[b, f, 0]
            for e in range(3):
                ql[b, d, 9 + e] = q[u, d, e] * w
    else:
        for d in range(3):
            for c in range(3):
                ql[b, d, c] = q[u, d, _ROW1[c]] * cols[b, c, 0] + q[u, d, _ROW2[c]] * cols[b, c, 1]
            for e in range(3):
                ql[b, d, 3 + e] = q[u, d, e] * w


@numba.njit(cache=True, nogil=True, inline="always")
def _block_entry(r, c, affine, w, cols, a, ql, b):
    """(L_uaᵀ Q L_ub)[r, c] for L_ua's columns (w, cols[a]) and ql[b] = Q L_ub."""
    if affine:
        if r < 9:
            return cols[a, r % 3, 0] * ql[b, r // 3, c]
        return w * ql[b, r - 9, c]
    if r < 3:
        return cols[a, r, 0] * ql[b, _ROW1[r], c] + cols[a, r, 1] * ql[b, _ROW2[r], c]
    return w * ql[b, r - 3, c]


@numba.njit(cache=True, nogil=True, inline="always")
def _add_block(blocks, s, affine, w, cols, a, ql, b):
    """blocks[s] (D, D) += L_uaᵀ (Q L_ub), row by row."""
    if affine:
        for d in range(3):
            for e in range(3):
                f = cols[a, e, 0]
                for c in range(12):
                    blocks[s, 3 * d + e, c] += f * ql[b, d, c]
        for e in range(3):
            for c in range(12):
                blocks[s, 9 + e, c] += w * ql[b, e, c]
    else:
        for r in range(3):
            f0 = cols[a, r, 0]
            f1 = cols[a, r, 1]
            i0 = _ROW1[r]
            i1 = _ROW2[r]
            for c in range(6):
                blocks[s, r, c] += f0 * ql[b, i0, c] + f1 * ql[b, i1, c]
        for e in range(3):
            for c in range(6):
                blocks[s, 3 + e, c] += w * ql[b, e, c]


@numba.njit(cache=True, nogil=True, inline="always")
def _add_block_transposed(blocks, s, affine, w, cols, a, ql, b):
    """blocks[s] (D, D) += (L_uaᵀ (Q L_ub))ᵀ, row by row."""
    if affine:
        for c in range(12):
            for d in range(3):
                q0 = ql[b, d, c]
                for e in range(3):
                    blocks[s, c, 3 * d + e] += cols[a, e, 0] * q0
            for e in range(3):
                blocks[s, c, 9 + e] += w * ql[b, e, c]
    else:
        for c in range(6):
            for r in range(3):
                blocks[s, c, r] += cols[a, r, 0] * ql[b, _ROW1[r], c] + cols[a, r, 1] * ql[b, _ROW2[r], c]
            for e in range(3):
                blocks[s, c, 3 + e] += w * ql[b, e, c]


@numba.njit(cache=True, nogil=True)
def _assemble(vectors, point_nodes, point_weights, q, indptr, neighbours, upper, start, incident, affine):
    num_nodes = len(indptr) - 1
    shift = np.empty(num_nodes, dtype=np.int64)                 # upper slot of full slot s in row j: s - shift[j]
    lower = 0
    for j in range(num_nodes):
        lower += upper[j] - indptr[j]
        shift[j] = lower
    if affine:                                                  # one body per node kind, its branches folded
        blocks = _accumulate(vectors, point_nodes, point_weights, q, indptr, neighbours, upper, shift, lower, True)
    else:
        blocks = _accumulate(vectors, point_nodes, point_weights, q, indptr, neighbours, upper, shift, lower, False)
    return _to_csr(blocks, indptr, neighbours, upper, shift)


@numba.njit(cache=True, nogil=True, inline="always")
def _accumulate(vectors, point_nodes, point_weights, q, indptr, neighbours, upper, shift, lower, affine):
    """The blocks (j, l), l >= j, of Bᵀ Q B (nb_upper, D, D), in one pass over the points."""
    n, k = point_nodes.shape
    dof = 12 if affine else 6
    blocks = np.zeros((len(neighbours) - lower, dof, dof))
    ql = np.empty((k, 3, dof))
    cols = np.empty((k, 3, 2))
    for u in range(n):
        for b in range(k):                                          # Q_u L_ub
            _block_columns(vectors, point_weights, u, b, affine, cols)
            _metric_times_block(q, u, point_weights[u, b], affine, cols, b, ql)
        for a in range(k):
            wa = point_weights[u, a]
            if wa == 0.0:
                continue
            j = point_nodes[u, a]
            for b in range(a, k):                                   # blocks (a, b), b >= a
                if point_weights[u, b] == 0.0:
                    continue
                l = point_nodes[u, b]
                if b == a:                                          # L_uaᵀ (Q_u L_ua)
                    _add_block(blocks, _slot(neighbours, upper[j], indptr[j + 1], j) - shift[j], affine, wa, cols,
                               a, ql, b)
                elif l == j:                                        # a node listed twice: the block and its transpose
                    _add_block_twice(blocks, _slot(neighbours, upper[j], indptr[j + 1], j) - shift[j], affine, wa,
                                     cols, a, ql, b)
                elif j < l:                                         # block (j, l); (l, j) is its transpose
                    _add_block(blocks, _slot(neighbours, upper[j], indptr[j + 1], l) - shift[j], affine, wa, cols,
                               a, ql, b)
                else:                                               # block (l, j) gets the transpose
                    _add_block_transposed(blocks, _slot(neighbours, upper[l], indptr[l + 1], j) - shift[l], affine,
                                          wa, cols, a, ql, b)
    return blocks


@numba.njit(cache=True, nogil=True)
def _add_block_twice(blocks, s, affine, w, cols, a, ql, b):
    """blocks[s] += L_uaᵀ (Q L_ub) and its transpose, entry by entry (two blend nodes of a point on one node)."""
    dof = blocks.shape[1]
    for r in range(dof):
        for c in range(dof):
            v = _block_entry(r, c, affine, w, cols, a, ql, b)
            blocks[s, r, c] += v
            blocks[s, c, r] += v


@numba.njit(cache=True, nogil=True)
def _to_csr(blocks, indptr, neighbours, upper, shift):
    """CSR (data, indices, row pointers) of Bᵀ Q B: row D j + r, the blocks of row j in order, those below the
    diagonal read transposed from the blocks above it."""
    num_nodes = len(indptr) - 1
    dof = blocks.shape[1]
    rows = np.empty(dof * num_nodes + 1, dtype=np.int64)
    rows[0] = 0
    data = np.empty(len(neighbours) * dof * dof)
    indices = np.empty(len(neighbours) * dof * dof, dtype=np.int64)
    mirror = upper + 1                  # row l's next slot (l, j), j > l, read transposed as block (j, l)
    at = 0
    for j in range(num_nodes):
        for r in range(dof):
            for s in range(indptr[j], indptr[j + 1]):
                l = neighbours[s]
                base = dof * l
                if s < upper[j]:                                     # below the diagonal: block (l, j) transposed
                    t = mirror[l] - shift[l]
                    for c in range(dof):
                        data[at] = blocks[t, c, r]
                        indices[at] = base + c
                        at += 1
                    if r == dof - 1:
                        mirror[l] += 1
                else:
                    t = s - shift[j]
                    for c in range(dof):
                        data[at] = blocks[t, r, c]
                        indices[at] = base + c
                        at += 1
            rows[dof * j + r + 1] = at
    return data, indices, rows


@numba.njit(cache=True, nogil=True, inline="always")
def _transpose_times(vectors, point_weights, u, b, affine, z, i, out, base):
    """out[base + c] += (L_ubᵀ z[i])[c] for z (., 3)."""
    w = point_weights[u, b]
    z0 = z[i, 0]
    z1 = z[i, 1]
    z2 = z[i, 2]
    if affine:
        for e in range(3):
            out[base + e] += w * vectors[u, b, e] * z0
        for e in range(3):
            out[base + 3 + e] += w * vectors[u, b, e] * z1
        for e in range(3):
            out[base + 6 + e] += w * vectors[u, b, e] * z2
        out[base + 9] += w * z0
        out[base + 10] += w * z1
        out[base + 11] += w * z2
    else:
        a0 = vectors[u, b, 0]
        a1 = vectors[u, b, 1]
        a2 = vectors[u, b, 2]
        out[base] += -w * a2 * z1 + w * a1 * z2
        out[base + 1] += w * a2 * z0 + -w * a0 * z2
        out[base + 2] += -w * a1 * z0 + w * a0 * z1
        out[base + 3] += w * z0
        out[base + 4] += w * z1
        out[base + 5] += w * z2


@numba.njit(cache=True, nogil=True)
def _gradient(vectors, point_nodes, point_weights, qr, affine, out):
    n, k = point_nodes.shape
    dof = 12 if affine else 6
    for u in range(n):
        for b in range(k):
            _transpose_times(vectors, point_weights, u, b, affine, qr, u, out, dof * point_nodes[u, b])


@numba.njit(cache=True, nogil=True)
def _apply(vectors, point_nodes, point_weights, q, x, affine, out):
    n, k = point_nodes.shape
    dof = 12 if affine else 6
    y = np.empty(3)
    z = np.empty((1, 3))
    for u in range(n):
        y[:] = 0.0
        for b in range(k):                                          # y = B_u x
            base = dof * point_nodes[u, b]
            w = point_weights[u, b]
            if affine:
                for d in range(3):
                    s = 0.0
                    for e in range(3):
                        s += w * vectors[u, b, e] * x[base + 3 * d + e]
                    s += w * x[base + 9 + d]
                    y[d] += s
            else:                       # row d of L: ω_{d+1} holds w a_{d+2}, ω_{d+2} -w a_{d+1}, t_d w
                a0 = vectors[u, b, 0]
                a1 = vectors[u, b, 1]
                a2 = vectors[u, b, 2]
                y[0] += w * a2 * x[base + 1] + -w * a1 * x[base + 2] + w * x[base + 3]
                y[1] += -w * a2 * x[base] + w * a0 * x[base + 2] + w * x[base + 4]
                y[2] += w * a1 * x[base] + -w * a0 * x[base + 1] + w * x[base + 5]
        for d in range(3):
            z[0, d] = q[u, d, 0] * y[0] + q[u, d, 1] * y[1] + q[u, d, 2] * y[2]
        for b in range(k):
            _transpose_times(vectors, point_weights, u, b, affine, z, 0, out, dof * point_nodes[u, b])


@numba.njit(cache=True, nogil=True)
def _diagonal(vectors, point_nodes, point_weights, q, affine, out):
    n, k = point_nodes.shape
    dof = 12 if affine else 6
    ql = np.empty((k, 3, dof))
    cols = np.empty((k, 3, 2))
    for u in range(n):
        for b in range(k):
            _block_columns(vectors, point_weights, u, b, affine, cols)
            _metric_times_block(q, u, point_weights[u, b], affine, cols, b, ql)
        for a in range(k):
            j = point_nodes[u, a]
            for b in range(k):
                if point_nodes[u, b] != j:
                    continue
                for c in range(dof):
                    out[dof * j + c] += _block_entry(c, c, affine, point_weights[u, a], cols, a, ql, b)
