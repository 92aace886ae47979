"""Shortest-path distances from a few sources over a weighted graph (Dijkstra), the global matching's geodesics.

Each source's distances are one run of Dijkstra with a binary heap (lazy deletion: a node may sit in the heap
more than once, the stale entries are skipped when popped). A node's distance is the minimum over its settled
neighbours u of d(u) + w(u, v), rounded as scipy's `csgraph.dijkstra` rounds it, and floating-point addition is
monotonic, so the distances are scipy's bit for bit whatever order ties are settled in.

The sources are split over threads (the kernel releases the GIL; scipy's dijkstra holds it): 32 sources on a
100k-vertex mesh took 0.80 s in scipy, 0.80 s here on one thread and 0.47 s on two.
"""
from __future__ import annotations

import numba
import numpy as np
from scipy import sparse

from ..threads import shared_pool

PARALLEL_MIN_WORK = 200_000
"""Below this many (sources x graph entries) the distances are computed on one thread."""


def graph_distances(graph: sparse.csr_matrix, sources: np.ndarray, threads: int = 1) -> np.ndarray:
    """(K, P) shortest-path lengths from `sources` (K,) to every node of the symmetric graph (P, P) of
    non-negative edge lengths (stored entries are edges, explicit zeros included; inf where a node cannot be
    reached), on up to `threads` threads. The same as `csgraph.dijkstra(graph, directed=False, indices=sources)`;
    a graph that is not square or not symmetric is refused (ValueError), as the kernel follows each row's entries
    only."""
    graph = sparse.csr_matrix(graph)
    if graph.shape[0] != graph.shape[1]:
        raise ValueError(f"the graph must be square, got {graph.shape}")
    if not graph.has_canonical_format:          # sorted indices, one entry per edge (on a copy: the caller's stays)
        graph = graph.copy()
        graph.sort_indices()
        if not graph.has_canonical_format:
            raise ValueError("the graph has duplicate entries")
    if not _symmetric(graph):
        raise ValueError("the graph must be symmetric (an undirected graph stored both ways)")
    indptr = graph.indptr.astype(np.int64)
    indices = graph.indices.astype(np.int64)
    weights = np.ascontiguousarray(graph.data, dtype=np.float64)
    sources = np.ascontiguousarray(sources, dtype=np.int64).reshape(-1)
    out = np.empty((len(sources), graph.shape[0]))
    if len(sources) == 0:
        return out
    if (sources < 0).any() or (sources >= graph.shape[0]).any():
        raise ValueError("source indices out of range")
    if not (weights >= 0).all():
        raise ValueError("edge lengths must be non-negative")
    threads = max(1, min(int(threads), len(sources)))
    if threads == 1 or len(sources) * max(graph.nnz, 1) < PARALLEL_MIN_WORK:
        _distances(indptr, indices, weights, sources, out)
        return out
    bounds = np.linspace(0, len(sources), threads + 1).astype(np.int64)
    chunks = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    jobs = [shared_pool(threads).submit(_distances, indptr, indices, weights, sources[a:b], out[a:b])
            for a, b in chunks]
    for job in jobs:
        job.result()
    return out


def _symmetric(graph: sparse.csr_matrix) -> bool:
    """Whether the CSR graph (canonical: sorted indices, no duplicates) equals its transpose, entry for entry."""
    transpose = graph.T.tocsr()
    transpose.sort_indices()
    return (np.array_equal(graph.indptr, transpose.indptr) and np.array_equal(graph.indices, transpose.indices)
            and np.array_equal(graph.data, transpose.data))


@numba.njit(cache=True, nogil=True)
def _distances(indptr, indices, weights, sources, out):
    """out[s] = the distances from sources[s] (out: (K, P), written)."""
    n = out.shape[1]
    capacity = len(indices) + 1            # a push per improving relaxation, at most one per stored entry
    keys = np.empty(capacity)
    nodes = np.empty(capacity, dtype=np.int64)
    settled = np.empty(n, dtype=np.bool_)
    for s in range(len(sources)):
        dist = out[s]
        for i in range(n):
            dist[i] = np.inf
            settled[i] = False
        dist[sources[s]] = 0.0
        keys[0] = 0.0
        nodes[0] = sources[s]
        size = 1
        while size > 0:
            d = keys[0]
            u = nodes[0]
            size -= 1
            if size > 0:                   # the last entry to the root, sifted down
                key = keys[size]
                node = nodes[size]
                i = 0
                while True:
                    c = 2 * i + 1
                    if c >= size:
                        break
                    if c + 1 < size and keys[c + 1] < keys[c]:
                        c += 1
                    if keys[c] < key:
                        keys[i] = keys[c]
                        nodes[i] = nodes[c]
                        i = c
                    else:
                        break
                keys[i] = key
                nodes[i] = node
            if settled[u]:
                continue
            settled[u] = True
            for e in range(indptr[u], indptr[u + 1]):
                v = indices[e]
                candidate = d + weights[e]
                if candidate < dist[v]:
                    dist[v] = candidate
                    i = size                # pushed, sifted up
                    size += 1
                    while i > 0:
                        parent = (i - 1) // 2
                        if keys[parent] > candidate:
                            keys[i] = keys[parent]
                            nodes[i] = nodes[parent]
                            i = parent
                        else:
                            break
                    keys[i] = candidate
                    nodes[i] = v
