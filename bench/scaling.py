"""Scaling study: time and memory of ours from 1k to 100k source vertices against up to 1M target points.

Shape: a lumpy torus meshed as a regular n_u x n_v grid (no poles, no boundary), warped by a smooth
RBF field (max 8% of the diagonal); the target is M points sampled on the warped surface. Each run is
one fresh process (bench.runner), so its ru_maxrss is the run's own peak.

For each run, one Gauss-Newton iteration is broken down from the result's timings (totals divided by
the iteration count): correspondence search, assembly of the normal equations, linear solve (with any
LM retries) and energy evaluation. Beside it, the floor it approaches:
    kd build / kd query   cKDTree over the M target points, and one query pass of the source points
                          actually matched per iteration (min(N, max_data_points)), k=1, all cores
    factor splu / chol    one factorization of a sparse SPD matrix of the solver's size (6 unknowns
                          per graph node; each node coupled to its 12 nearest nodes by dense 6x6
                          blocks): scipy SuperLU (COLAMD), and cholespy when it is installed
"""
from __future__ import annotations

import time

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse import linalg as splinalg
from scipy.spatial import cKDTree

from .case import Case, bbox_diagonal
from .formatting import number, seconds
from .methods import Options
from .runner import run_isolated
from .synthetic import rbf_warp

FULL_RUNS = [(1_000, 1_000), (1_000, 1_000_000), (10_000, 10_000), (10_000, 1_000_000),
             (100_000, 100_000), (100_000, 1_000_000)]
QUICK_RUNS = [(1_000, 1_000), (10_000, 100_000)]
DOF_PER_NODE = 6
NODE_COUPLING = 12


def torus(n_vertices: int) -> trimesh.Trimesh:
    """A lumpy torus with about `n_vertices` vertices on a regular grid (aspect 8:5 around:across)."""
    nv = max(8, int(round(np.sqrt(n_vertices / 1.6))))
    nu = max(8, int(round(n_vertices / nv)))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, nu, endpoint=False),
                       np.linspace(0, 2 * np.pi, nv, endpoint=False), indexing="ij")
    r = 0.5 * (1 + 0.15 * np.sin(3 * u) * np.cos(2 * v))
    big = 1.5 + 0.1 * np.cos(2 * u)
    pts = np.stack([(big + r * np.cos(v)) * np.cos(u), (big + r * np.cos(v)) * np.sin(u) * 0.8,
                    r * np.sin(v)], axis=-1).reshape(-1, 3)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b = idx, np.roll(idx, -1, axis=0)
    c, d = np.roll(b, -1, axis=1), np.roll(a, -1, axis=1)
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(pts, faces, process=False)


def scaling_case(n_source: int, n_target: int, seed: int = 7) -> Case:
    mesh = torus(n_source)
    src = np.asarray(mesh.vertices)
    warped = rbf_warp(src, seed=seed)
    tgt, _ = trimesh.sample.sample_surface(trimesh.Trimesh(warped, mesh.faces, process=False), n_target, seed=seed)
    return Case(name=f"scaling/{n_source}-{n_target}", group="scaling",
                description="lumpy torus, smooth RBF warp, target sampled as points",
                source_vertices=src, source_faces=np.asarray(mesh.faces, dtype=np.int64),
                target_vertices=np.asarray(tgt, dtype=np.float64), target_faces=None,
                gt_vertices=warped, gt_faces=np.asarray(mesh.faces, dtype=np.int64), diagonal=bbox_diagonal(warped))


def kdtree_cost(source: np.ndarray, target: np.ndarray, queries: int) -> dict:
    t0 = time.perf_counter()
    tree = cKDTree(target)
    t1 = time.perf_counter()
    tree.query(source[:queries], k=1, workers=-1)
    t2 = time.perf_counter()
    return {"kd_build_s": t1 - t0, "kd_query_s": t2 - t1, "kd_queries": int(queries)}


def graph_matrix(nodes: np.ndarray, coupling: int = NODE_COUPLING, dof: int = DOF_PER_NODE) -> sparse.csc_matrix:
    """SPD matrix with the solver's sparsity: (L + I) kron (0.1 ones + I), L the kNN-graph Laplacian."""
    k = min(coupling + 1, len(nodes))
    _, nbr = cKDTree(nodes).query(nodes, k=k)
    rows = np.repeat(np.arange(len(nodes)), k - 1)
    cols = nbr[:, 1:].ravel()
    adj = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(nodes),) * 2).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    lap = sparse.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj + sparse.identity(len(nodes))
    block = 0.1 * np.ones((dof, dof)) + np.eye(dof)
    return sparse.kron(lap, sparse.csr_matrix(block), format="csc")


def factorization_cost(matrix: sparse.csc_matrix) -> dict:
    out = {"matrix_size": int(matrix.shape[0]), "matrix_nnz": int(matrix.nnz)}
    rhs = np.ones(matrix.shape[0])
    t0 = time.perf_counter()
    lu = splinalg.splu(matrix, permc_spec="COLAMD")
    out["factor_splu_s"] = time.perf_counter() - t0
    lu.solve(rhs)
    try:
        from cholespy import CholeskySolverD, MatrixType
    except ImportError:
        out["factor_cholespy_s"] = None
        return out
    coo = matrix.tocoo()
    t0 = time.perf_counter()
    chol = CholeskySolverD(matrix.shape[0], coo.row.astype(np.int32), coo.col.astype(np.int32),
                           coo.data.astype(np.float64), MatrixType.COO)
    out["factor_cholespy_s"] = time.perf_counter() - t0
    x = np.zeros_like(rhs)
    chol.solve(rhs, x)
    return out


def run_scaling(timeout_s: float = 300.0, quick: bool = False, runs=None) -> dict:
    import sys

    from . import metrics
    try:
        from solver import RegistrationParams
        max_data = RegistrationParams().max_data_points
    except Exception:  # the study still reports the floor without the solver
        max_data = 30000
    rows = []
    for n_src, n_tgt in runs or (QUICK_RUNS if quick else FULL_RUNS):
        case = scaling_case(n_src, n_tgt)
        rec, vertices = run_isolated(case, "ours", Options(), timeout_s)
        row = {"source_vertices": len(case.source_vertices), "target_points": len(case.target_vertices),
               "status": rec.status, "reason": rec.reason, "wall_s": rec.wall_s, "peak_rss_mb": rec.peak_rss_mb,
               "iterations": rec.iterations}
        if vertices is not None:
            row["mean_error"] = metrics.score(vertices, case)["mean"]
            d = rec.details
            row["num_nodes"] = d.get("num_nodes")
            row["timings"] = d.get("timings", {})
            its = max(rec.iterations or 0, 1)
            row["per_iteration"] = {k: row["timings"].get(k, 0.0) / its
                                    for k in ("correspondences", "assembly", "linear_solve", "evaluate")}
        queries = min(len(case.source_vertices), max_data)
        row.update(kdtree_cost(case.source_vertices, case.target_vertices, queries))
        if row.get("num_nodes"):
            rng = np.random.default_rng(0)
            nodes = case.source_vertices[rng.choice(len(case.source_vertices), row["num_nodes"], replace=False)]
            row.update(factorization_cost(graph_matrix(nodes)))
        rows.append(row)
        print(f"[scaling] {n_src} -> {n_tgt}: {rec.status} {rec.reason or ''} "
              f"{(rec.wall_s or 0):.1f}s {(rec.peak_rss_mb or 0):.0f} MB", file=sys.stderr, flush=True)
    return {"runs": rows, "max_data_points": max_data,
            "note": "per-iteration times are the result's phase totals divided by its iterations"}


def markdown(study: dict) -> str:
    head = ["source V", "target pts", "status", "total s", "peak MB", "iters", "nodes", "mean err %",
            "corr s/it", "assembly s/it", "solve s/it", "eval s/it", "kd build s", "kd query s",
            "factor splu s", "factor cholespy s", "matrix n"]
    lines = ["## Scaling (ours)", "",
             "One Gauss-Newton iteration, from the result's timings (phase totals / iterations), beside the floor: "
             f"one cKDTree build over the target and one query pass of min(V, {study['max_data_points']}) points, and "
             "one factorization of a sparse SPD matrix of the solver's size (6 unknowns per node, each node coupled "
             "to its 12 nearest).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in study["runs"]:
        pi = r.get("per_iteration", {})
        status = "ok" if r["status"] == "ok" else f"**FAILED**: {r['reason']}"
        lines.append("| " + " | ".join([
            str(r["source_vertices"]), str(r["target_points"]), status, seconds(r["wall_s"]),
            number(r["peak_rss_mb"], 0),
            number(r["iterations"]), number(r.get("num_nodes")), number(r.get("mean_error")),
            number(pi.get("correspondences"), 3), number(pi.get("assembly"), 3), number(pi.get("linear_solve"), 3),
            number(pi.get("evaluate"), 3), number(r.get("kd_build_s"), 3), number(r.get("kd_query_s"), 3),
            number(r.get("factor_splu_s"), 3), number(r.get("factor_cholespy_s"), 3),
            number(r.get("matrix_size"))]) + " |")
    return "\n".join(lines)
