"""Robust kernels on the data term, by iteratively reweighted least squares (IRLS).

A robust data term Σ ρ(d_p) over the pair distances d_p = ‖f(v_p) - c_p‖ is minimized by
least squares with per-pair weights w(d) = ρ'(d)/d, recomputed at every re-match (each
Gauss-Newton step already re-matches, so the loop is IRLS as it stands). With scale σ:

    welsch         ρ(d) = σ² (1 - exp(-d²/2σ²)),     w(d) = exp(-d²/2σ²)
    geman_mcclure  ρ(d) = (d²/2) / (1 + d²/σ²),      w(d) = 1 / (1 + d²/σ²)²
    cauchy         ρ(d) = (σ²/2) log(1 + d²/σ²),     w(d) = 1 / (1 + d²/σ²)   (for the ARAP edges only; not a
                                                         robust_kernel choice)

The weights multiply the match weights, after the hard rejections (distance, normals,
boundary, many-to-one), which still remove what is clearly wrong.

Scale: σ is annealed geometrically from robust_scale_start to robust_scale_end times the
node spacing over the stiffness stages, wide while the stiff stages find the large motion,
narrow once the soft stages fit details. It is relative to the node spacing, not to the
median residual, because the median is what outliers and unmatched parts corrupt (on a
target with 50 % sparse noise the median residual is the noise), while the node spacing is
the length the graph can resolve: a residual much larger than it cannot be a detail the
current graph is about to fit. σ never falls below ROBUST_FLOOR_SPACINGS sample spacings,
so a target's own sampling noise keeps its weight.

The same kernels reweight the ARAP regularizer's edges (arap_edge_weights, RegistrationParams.
arap_robust_strain): there the distance is an edge's mismatch and σ a strain times the node spacing.
"""
from __future__ import annotations

import numpy as np

ROBUST_FLOOR_SPACINGS = 2.0
"""σ ≥ this many sample spacings (max of source and target)."""


def kernel_weights(kind: str, distance: np.ndarray, scale: float) -> np.ndarray:
    """(P,) IRLS weights in (0, 1] for pair distances (P,) at scale σ; ones for kind 'none'."""
    if kind == "none":
        return np.ones_like(distance)
    z = (distance / scale) ** 2
    if kind == "welsch":
        return np.exp(-0.5 * z)
    if kind == "geman_mcclure":
        return 1.0 / (1.0 + z) ** 2
    if kind == "cauchy":
        return 1.0 / (1.0 + z)
    raise ValueError(f"unknown robust kernel {kind!r}")


def kernel_scales(start: float, end: float, stages: int, node_spacing: float, sample_spacing: float) -> list[float]:
    """σ per stiffness stage (stages,), geometric from start·h to end·h, floored at a few sample spacings."""
    if stages == 1:
        factors = [end]
    else:
        ratio = (end / start) ** (1.0 / (stages - 1))
        factors = [start * ratio**i for i in range(stages)]
    floor = ROBUST_FLOOR_SPACINGS * sample_spacing
    return [max(f * node_spacing, floor) for f in factors]


def arap_edge_weights(mismatch: np.ndarray, strain: float, node_spacing: float) -> np.ndarray:
    """(E,) Cauchy IRLS weights of the ARAP edges for their mismatches (E,) at σ = strain · h, scaled to mean 1.

    Least-squares ARAP spreads a bend over every edge near it (and the surface slides along with the
    spread); with these weights the few edges that must strain (at a joint) count less than the rigid
    rest, so the deformation concentrates where the data demands it. The mean-1 scaling keeps the stage's
    stiffness meaning the same total rigidity.
    """
    weights = kernel_weights("cauchy", mismatch, strain * node_spacing)
    mean = float(weights.mean()) if len(weights) else 1.0
    return weights / mean if mean > 0 else np.ones_like(weights)
