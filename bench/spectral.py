"""Spectral maps on the FAUST pose pairs: ZoomOut refinement of a vertex map, against the registration's own maps.

A study for the global initialization (issue "Accuracy"): would a functional map, refined spectrally (ZoomOut,
Melzi et al. 2019), fix the limbs that the first solve puts on the wrong part? Per pair `tr_reg_0i0 -> tr_reg_0ij`
(the registrations share their vertices, so the true map is the identity), each vertex map is scored by the
distance of its image from the true vertex, in fractions of the target's bounding-box diagonal:

- first    the first solve's map (the defaults without the global matching and the stretch pass): each deformed
           vertex's nearest target vertex;
- defaults the defaults' map, the same way;
- zoomout(first), zoomout(defaults), zoomout(truth): ZoomOut started from that map (from the identity for the
  last: how close the spectral map itself can come).

ZoomOut on the cotangent Laplacians' first K eigenvectors (lumped masses, Φᵀ M Φ = I), k growing from --start to K
by --step: C_k = Φ_S[:, :k]ᵀ M_S Φ_T[T, :k] (the map's pull-back in the two bases), then T(i) = the target vertex
whose Φ_T[j, :k] is nearest to Φ_S[i, :k] C_k.

    python -m bench.spectral [--pairs 000-007 040-049 ...] [--eigen 60] [--start 4] [--step 2]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as splinalg
from scipy.spatial import cKDTree

from . import faust

DEFAULT_PAIRS = ("000-007", "040-049", "060-067")


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sparse.csc_matrix, np.ndarray]:
    """The cotangent Laplacian L (N, N) (positive semi-definite) and the lumped vertex areas (N,) of a mesh."""
    n = len(vertices)
    rows, cols, weights = [], [], []
    for k in range(3):
        i, j, o = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        u, v = vertices[i] - vertices[o], vertices[j] - vertices[o]
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-12)
        rows += [i, j]
        cols += [j, i]
        weights += [0.5 * cot, 0.5 * cot]
    w = sparse.csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    laplacian = sparse.diags(np.asarray(w.sum(axis=1)).ravel()) - w
    face_area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                              vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    area = np.zeros(n)
    np.add.at(area, faces.ravel(), np.repeat(face_area / 3, 3))
    return laplacian.tocsc(), area


def eigenbasis(vertices: np.ndarray, faces: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The first `count` eigenvectors Φ (N, count) of L φ = λ M φ, M-orthonormal, and the masses (N,)."""
    laplacian, area = cotangent_laplacian(vertices, faces)
    values, vectors = splinalg.eigsh(laplacian, k=count, M=sparse.diags(area).tocsc(), sigma=-1e-8, which="LM")
    return vectors[:, np.argsort(values)], area


def zoomout(phi_s: np.ndarray, mass_s: np.ndarray, phi_t: np.ndarray, vertex_map: np.ndarray, start: int,
            stop: int, step: int) -> np.ndarray:
    """The source-to-target vertex map (N_S,) after ZoomOut from `vertex_map` (N_S,), at k = start, start + step,
    ... up to stop (stop itself only when step divides stop - start); phi_s (N_S, K), phi_t (N_T, K) the bases,
    mass_s (N_S,) the source's vertex areas."""
    for k in range(start, stop + 1, step):
        pullback = phi_s[:, :k].T @ (mass_s[:, None] * phi_t[vertex_map, :k])          # (k, k)
        vertex_map = cKDTree(phi_t[:, :k]).query(phi_s[:, :k] @ pullback, k=1)[1]
    return vertex_map


def map_errors(vertex_map: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N,) distance of each source vertex's image from its true counterpart (the same index), over the diagonal."""
    return np.linalg.norm(target[vertex_map] - target, axis=1) / float(np.linalg.norm(np.ptp(target, axis=0)))


def run_pair(data: Path, name: str, eigen: int, start: int, step: int) -> list[dict]:
    """The rows of one FAUST pair: per vertex map (module docstring), the median error, the shares over 0.01,
    0.03 and 0.1, the ZoomOut CPU seconds (None for the registration's own maps) and the two bases' CPU seconds."""
    import solver
    from solver.threads import thread_budget
    src, tgt, _ = faust.make_inputs(data, name, "mesh")
    vs, fs = np.asarray(src.vertices, dtype=np.float64), np.asarray(src.faces)
    vt, ft = np.asarray(tgt.vertices, dtype=np.float64), np.asarray(tgt.faces)
    tree = cKDTree(vt)
    with thread_budget(1):
        first = solver.register(src, tgt, {"global_matching": False, "stretch_refinement": False})
        defaults = solver.register(src, tgt)
    maps = {"first": tree.query(first.vertices)[1], "defaults": tree.query(defaults.vertices)[1]}
    seconds: dict[str, float] = {}
    t0 = time.process_time()
    phi_s, mass_s = eigenbasis(vs, fs, eigen)
    phi_t, _ = eigenbasis(vt, ft, eigen)
    basis_seconds = time.process_time() - t0
    for label, start_map in [("first", maps["first"]), ("defaults", maps["defaults"]),
                             ("truth", np.arange(len(vt)))]:
        t0 = time.process_time()
        maps[f"zoomout({label})"] = zoomout(phi_s, mass_s, phi_t, start_map, start, eigen, step)
        seconds[f"zoomout({label})"] = time.process_time() - t0
    rows = []
    for label, vertex_map in maps.items():
        e = map_errors(vertex_map, vt)
        rows.append({"pair": name, "map": label, "median": float(np.median(e)), "over_1": float(np.mean(e > 0.01)),
                     "over_3": float(np.mean(e > 0.03)), "over_10": float(np.mean(e > 0.1)),
                     "cpu": seconds.get(label), "basis_cpu": basis_seconds})
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m bench.spectral", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=faust.DEFAULT_DATA)
    p.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS), help="pair names like 000-007")
    p.add_argument("--eigen", type=int, default=60, help="eigenvectors per shape (ZoomOut's last k)")
    p.add_argument("--start", type=int, default=4, help="ZoomOut's first k")
    p.add_argument("--step", type=int, default=2, help="ZoomOut's increment of k")
    args = p.parse_args(argv)
    print(f"eigenvectors {args.eigen}, ZoomOut k = {args.start}..{args.eigen} step {args.step}")
    print("| pair | map | median | share over 0.01 | over 0.03 | over 0.1 | cpu s (ZoomOut; the two bases) |")
    print("|---|---|---|---|---|---|---|")
    for name in args.pairs:
        for r in run_pair(args.data, name, args.eigen, args.start, args.step):
            cpu = "" if r["cpu"] is None else f"{r['cpu']:.1f}; {r['basis_cpu']:.1f}"
            print(f"| {r['pair']} | {r['map']} | {r['median']:.4f} | {r['over_1']:.2f} | {r['over_3']:.2f} "
                  f"| {r['over_10']:.2f} | {cpu} |", flush=True)


if __name__ == "__main__":
    main()
