"""Bᵀ Q B and Bᵀ Q r of point-pair data terms from the point Jacobian's dense blocks (solver.energies.data).

Point u's Jacobian B_u (3, D M) is nonzero only at its blend nodes j_k: B_u = Σ_k L_uk at columns D j_k..,
with the local blocks L (U, K, 3, D) (rotation nodes, D = 6: w_k [-[a_k]×  I]; affine nodes, D = 12:
w_k [I ⊗ (v - g_k)ᵀ  I]). Then Bᵀ Q B is the sum over points and blend-node pairs (k, l) of the D x D blocks
L_ukᵀ Q_u L_ul at node pair (j_k, j_l), computed into the node-pair pattern of the points (the pairs of nodes
with non-zero weights at one point, built by `node_pattern` in one pass) and returned as CSR with sorted indices.
"""
from __future__ import annotations

import numba
import numpy as np
from scipy import sparse

ROTATION_DOF = 6


def rotation_blocks(arms, point_weights) -> np.ndarray:
    """L (U, K, 3, 6) for rotation nodes from the arms (U, K, 3) and blend weights (U, K): in row d, ω's columns
    (d+1)%3 and (d+2)%3 hold w a_{(d+2)%3} and -w a_{(d+1)%3} (the row of -w [a]×), t's column d holds w."""
    out = np.empty(np.shape(point_weights) + (3, ROTATION_DOF))
    _rotation_blocks(np.ascontiguousarray(arms, dtype=np.float64),
                     np.ascontiguousarray(point_weights, dtype=np.float64), out)
    return out


def node_pattern(point_nodes, point_weights, num_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """The node pairs (j, l) that share a point, both with non-zero weight: (indptr (M+1,), neighbours (nb,)),
    row j's neighbours l sorted in neighbours[indptr[j]:indptr[j+1]]; block s of the assembly is pair s."""
    return _node_pattern(_i(point_nodes), _f(point_weights), int(num_nodes))


def normal_matrix(local, point_nodes, point_weights, q, num_nodes: int) -> sparse.csr_matrix:
    """Bᵀ Q B (D M, D M) CSR from local blocks L (U, K, 3, D), blend nodes / weights (U, K), metrics Q (U, 3, 3)."""
    local, nodes, weights = _f(local), _i(point_nodes), _f(point_weights)
    indptr, neighbours = _node_pattern(nodes, weights, int(num_nodes))
    dof = local.shape[3]
    data, indices, rows = _assemble(local, nodes, weights, _f(q), indptr, neighbours)
    matrix = sparse.csr_matrix((data, indices, rows), shape=(dof * num_nodes, dof * num_nodes))
    matrix.has_sorted_indices = True
    return matrix


def gradient(local, point_nodes, qr, num_nodes: int) -> np.ndarray:
    """Bᵀ (Q r) (D M,) from local blocks L (U, K, 3, D), blend nodes (U, K) and Q r (U, 3)."""
    out = np.zeros(local.shape[3] * int(num_nodes))
    _gradient(_f(local), _i(point_nodes), _f(qr), out)
    return out


def apply_normal(local, point_nodes, q, x) -> np.ndarray:
    """(Bᵀ Q B) x (D M,) for x (D M,), without forming Bᵀ Q B."""
    out = np.zeros(len(x))
    _apply(_f(local), _i(point_nodes), _f(q), _f(x), out)
    return out


def normal_diagonal(local, point_nodes, q, num_nodes: int) -> np.ndarray:
    """diag(Bᵀ Q B) (D M,), a node listed twice by one point included (the cross terms of its two blocks)."""
    out = np.zeros(local.shape[3] * int(num_nodes))
    _diagonal(_f(local), _i(point_nodes), _f(q), out)
    return out


def jacobian_matrix(local, point_nodes, num_nodes: int) -> sparse.csr_matrix:
    """B (3U, D M) CSR: row 3u + d, column D j_k + c holds L[u, k, d, c] (summed when a node is listed twice)."""
    u, k, _, dof = local.shape
    rows = np.broadcast_to(3 * np.arange(u)[:, None, None, None] + np.arange(3)[None, None, :, None], local.shape)
    cols = np.broadcast_to(dof * np.asarray(point_nodes)[:, :, None, None] + np.arange(dof), local.shape)
    return sparse.csr_matrix((local.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * u, dof * int(num_nodes)))


def _f(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _rotation_blocks(arms, point_weights, out):
    n, k = point_weights.shape
    for u in range(n):
        for b in range(k):
            w = point_weights[u, b]
            for d in range(3):
                for c in range(6):
                    out[u, b, d, c] = 0.0
                out[u, b, d, (d + 1) % 3] = w * arms[u, b, (d + 2) % 3]
                out[u, b, d, (d + 2) % 3] = -w * arms[u, b, (d + 1) % 3]
                out[u, b, d, 3 + d] = w


@numba.njit(cache=True, nogil=True)
def _node_pattern(point_nodes, point_weights, num_nodes):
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
        neighbours[first:count] = np.sort(neighbours[first:count])
        indptr[j + 1] = count
    return indptr, neighbours[:count].copy()


@numba.njit(cache=True, nogil=True)
def _assemble(local, point_nodes, point_weights, q, indptr, neighbours):
    n, k, _, dof = local.shape
    num_nodes = len(indptr) - 1
    blocks = np.zeros((len(neighbours), dof, dof))
    ql = np.empty((k, 3, dof))
    for u in range(n):
        for b in range(k):                                          # Q_u L_ub
            for d in range(3):
                for c in range(dof):
                    ql[b, d, c] = q[u, d, 0] * local[u, b, 0, c] + q[u, d, 1] * local[u, b, 1, c] \
                        + q[u, d, 2] * local[u, b, 2, c]
        for a in range(k):
            if point_weights[u, a] == 0.0:
                continue
            j = point_nodes[u, a]
            lo = indptr[j]
            for b in range(a, k):                                   # blocks (a, b), b >= a, and their transposes
                if point_weights[u, b] == 0.0:
                    continue
                l = point_nodes[u, b]
                s = _slot(neighbours, lo, indptr[j + 1], l)
                if b == a:
                    for r in range(dof):                             # L_uaᵀ (Q_u L_ua)
                        l0 = local[u, a, 0, r]
                        l1 = local[u, a, 1, r]
                        l2 = local[u, a, 2, r]
                        for c in range(dof):
                            blocks[s, r, c] += l0 * ql[b, 0, c] + l1 * ql[b, 1, c] + l2 * ql[b, 2, c]
                    continue
                t = _slot(neighbours, indptr[l], indptr[l + 1], j)
                for r in range(dof):                                 # L_uaᵀ (Q_u L_ub) and its transpose
                    l0 = local[u, a, 0, r]
                    l1 = local[u, a, 1, r]
                    l2 = local[u, a, 2, r]
                    for c in range(dof):
                        v = l0 * ql[b, 0, c] + l1 * ql[b, 1, c] + l2 * ql[b, 2, c]
                        blocks[s, r, c] += v
                        blocks[t, c, r] += v
    rows = np.empty(dof * num_nodes + 1, dtype=np.int64)              # CSR: row D j + r, the blocks of row j
    rows[0] = 0
    data = np.empty(len(neighbours) * dof * dof)
    indices = np.empty(len(neighbours) * dof * dof, dtype=np.int64)
    at = 0
    for j in range(num_nodes):
        for r in range(dof):
            for s in range(indptr[j], indptr[j + 1]):
                base = dof * neighbours[s]
                for c in range(dof):
                    data[at] = blocks[s, r, c]
                    indices[at] = base + c
                    at += 1
            rows[dof * j + r + 1] = at
    return data, indices, rows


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


@numba.njit(cache=True, nogil=True)
def _gradient(local, point_nodes, qr, out):
    n, k, _, dof = local.shape
    for u in range(n):
        for b in range(k):
            base = dof * point_nodes[u, b]
            for c in range(dof):
                out[base + c] += local[u, b, 0, c] * qr[u, 0] + local[u, b, 1, c] * qr[u, 1] \
                    + local[u, b, 2, c] * qr[u, 2]


@numba.njit(cache=True, nogil=True)
def _apply(local, point_nodes, q, x, out):
    n, k, _, dof = local.shape
    y = np.empty(3)
    z = np.empty(3)
    for u in range(n):
        y[:] = 0.0
        for b in range(k):
            base = dof * point_nodes[u, b]
            for d in range(3):
                s = 0.0
                for c in range(dof):
                    s += local[u, b, d, c] * x[base + c]
                y[d] += s
        for d in range(3):
            z[d] = q[u, d, 0] * y[0] + q[u, d, 1] * y[1] + q[u, d, 2] * y[2]
        for b in range(k):
            base = dof * point_nodes[u, b]
            for c in range(dof):
                out[base + c] += local[u, b, 0, c] * z[0] + local[u, b, 1, c] * z[1] + local[u, b, 2, c] * z[2]


@numba.njit(cache=True, nogil=True)
def _diagonal(local, point_nodes, q, out):
    n, k, _, dof = local.shape
    for u in range(n):
        for a in range(k):
            j = point_nodes[u, a]
            for b in range(k):
                if point_nodes[u, b] != j:
                    continue
                for c in range(dof):
                    s = 0.0
                    for d in range(3):
                        s += local[u, a, d, c] * (q[u, d, 0] * local[u, b, 0, c] + q[u, d, 1] * local[u, b, 1, c]
                                                  + q[u, d, 2] * local[u, b, 2, c])
                    out[dof * j + c] += s
