"""Rigid alignment: Horn's closed-form absolute orientation, and rigid ICP built on it.

Horn (1987), "Closed-form solution of absolute orientation using unit quaternions":
for weighted pairs (p_i, q_i) with centroids p̄, q̄ and cross-covariance
S = Σ w_i (p_i - p̄)(q_i - q̄)ᵀ, the rotation minimizing Σ w_i ‖R p_i + t - q_i‖² is
the unit quaternion of the largest eigenvalue of the symmetric 4x4 matrix

    N = [[Sxx+Syy+Szz, Syz-Szy,      Szx-Sxz,      Sxy-Syx    ],
         [Syz-Szy,     Sxx-Syy-Szz,  Sxy+Syx,      Szx+Sxz    ],
         [Szx-Sxz,     Sxy+Syx,     -Sxx+Syy-Szz,  Syz+Szy    ],
         [Sxy-Syx,     Szx+Sxz,      Syz+Szy,     -Sxx-Syy+Szz]]

and t = q̄ - R p̄.
"""
from __future__ import annotations

import numpy as np


def horn_rigid(p: np.ndarray, q: np.ndarray, weights: np.ndarray | None = None):
    """Best rotation R (3, 3) and translation t (3,) with R p_i + t ≈ q_i.

    p, q    : (N, 3) paired points
    weights : (N,) non-negative, or None for equal weights
    """
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    wsum = w.sum()
    if not wsum > 0:
        return np.eye(3), np.zeros(3)
    p_bar = (w[:, None] * p).sum(axis=0) / wsum
    q_bar = (w[:, None] * q).sum(axis=0) / wsum
    s = ((p - p_bar) * w[:, None]).T @ (q - q_bar)          # (3, 3)
    sxx, sxy, sxz = s[0]
    syx, syy, syz = s[1]
    szx, szy, szz = s[2]
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    _, vecs = np.linalg.eigh(n)
    rot = quaternion_to_matrix(vecs[:, -1])
    return rot, q_bar - rot @ p_bar


def quaternion_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the unit quaternion (w, x, y, z)."""
    w, x, y, z = quat / np.linalg.norm(quat)
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])


def to_homogeneous(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    mat = np.eye(4)
    mat[:3, :3] = rot
    mat[:3, 3] = trans
    return mat
