"""Per-point metrics of point-pair data terms (solver.energies.data): each pair p of source point u(p) and target
c_p with normal n_p and weights α_p, β_p has the metric M_p = α_p n_p n_pᵀ + β_p I, and

    Q_u = Σ_{u(p) = u} M_p,    (Q r)_u = Σ_{u(p) = u} M_p (f_u - c_p),    r·r = Σ_p (f_u - c_p)ᵀ M_p (f_u - c_p)."""
from __future__ import annotations

import numba
import numpy as np


def pair_metrics(moved, pair_point, targets, normals, plane_weight, point_weight) -> tuple[np.ndarray, np.ndarray,
                                                                                            float]:
    """Q (U, 3, 3), Q r (U, 3) and r·r for the deformed points moved (U, 3) and the pairs: pair_point (P,),
    targets (P, 3), normals (P, 3), plane_weight α (P,), point_weight β (P,)."""
    q = np.zeros((len(moved), 3, 3))
    qr = np.zeros((len(moved), 3))
    f = np.ascontiguousarray
    energy = _pair_metrics(f(moved, dtype=np.float64), f(pair_point, dtype=np.int64), f(targets, dtype=np.float64),
                           f(normals, dtype=np.float64), f(plane_weight, dtype=np.float64),
                           f(point_weight, dtype=np.float64), q, qr)
    return q, qr, float(energy)


@numba.njit(cache=True, nogil=True)
def _pair_metrics(moved, pair_point, targets, normals, plane_weight, point_weight, q, qr):
    energy = 0.0
    m = np.empty((3, 3))
    diff = np.empty(3)
    for p in range(len(pair_point)):
        u = pair_point[p]
        alpha = plane_weight[p]
        beta = point_weight[p]
        for i in range(3):
            diff[i] = moved[u, i] - targets[p, i]
            for j in range(3):
                m[i, j] = alpha * normals[p, i] * normals[p, j]
            m[i, i] += beta
        for i in range(3):
            s = 0.0
            for j in range(3):
                q[u, i, j] += m[i, j]
                s += m[i, j] * diff[j]
            qr[u, i] += s
            energy += diff[i] * s
    return energy
