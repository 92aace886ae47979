"""The photometric data term: colors help where geometry alone cannot see the motion (colored ICP, Park, Zhou and
Koltun, ICCV 2017, on the deformation graph).

Every target point t gets a color gradient d_t (3,) on its tangent plane, fitted once from its k nearest
neighbours j (batched least squares over all points):

    d_t = argmin_d  Σ_j (c_j - c_t - dᵀ(v_j - v_t))² + μ (nᵀd)²,     then the normal component removed,

so C_t(p) = c_t + d_tᵀ(p - v_t) is the target's color near t, constant along the normal. A matched pair (source
point with color c_s, target point t) contributes, per color channel,

    r = √w (c_s - C_t(f(v))),

and with d̂ = d/‖d‖, α' = w ‖d‖² and c' = v_t + d̂ (c_s - c_t)/‖d‖ that is exactly a point-to-plane row
√α' d̂ᵀ(f(v) - c') (the sign aside): the photometric pairs are PointPairTerm pairs, with its analytic Jacobians and
normal equations. The weight w is the geometric pair weight x color_weight / (C median ‖d‖²) with C channels
(so color_weight 1 holds a pair with a typical gradient along that gradient as firmly as the point-to-plane row
holds it along the normal,
whatever the texture's contrast), times a Welsch kernel on the color residual. Pairs whose gradient is below
FLAT_FRACTION of the median are dropped: on a flat color the row carries no information.

A global gain and offset between the inputs (another camera, other lighting) is removed per stiffness stage by
matching the robust mean and spread (median, MAD) of the two sides' colors over the matched pairs
(`gain_offset`), which does not need the matches to be right, only to cover the same part.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .energies import PointPairTerm
from .spatial import query_workers

LUMA = np.array([0.2126, 0.7152, 0.0722])
"""Rec. 709 luma weights (on the sRGB-encoded values)."""
OPPONENT = np.array([[0.2126, 0.7152, 0.0722],      # luma
                     [0.5, -0.5, 0.0],               # red-green
                     [0.25, 0.25, -0.5]])            # yellow-blue
"""color_mode 'rgb': luma and two opponent channels (a linear map of R, G, B)."""
GRADIENT_NEIGHBORS = 10
"""k of the target's color-gradient fits."""
NORMAL_DAMPING = 1.0
"""μ of the gradient fit, relative to the mean tangent second moment of the neighbours."""
FLAT_FRACTION = 0.05
"""Pairs whose target color gradient is below this x the median gradient norm are dropped."""
MAD_SIGMA = 1.4826
"""MAD to standard deviation of a normal distribution."""
GAIN_LIMITS = (0.2, 5.0)
"""The estimated gain is clipped to this range (a degenerate spread on one side cannot blow it up)."""


def color_values(colors: np.ndarray, mode: str) -> np.ndarray:
    """(N, C) channels of sRGB colors (N, 3): luminance (C = 1) or luma plus two opponent channels (C = 3)."""
    if mode == "luminance":
        return (colors @ LUMA)[:, None]
    if mode == "rgb":
        return colors @ OPPONENT.T
    raise ValueError(f"unknown color_mode {mode!r}")


@dataclass(frozen=True)
class ColorField:
    """A target's colors as a field: values (T, C) per target point, tangent gradients (T, C, 3), and the median
    gradient norm over the non-flat points (the term's unit)."""

    values: np.ndarray
    gradients: np.ndarray
    norms: np.ndarray
    median_norm: float


def color_gradients(points: np.ndarray, normals: np.ndarray, values: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """(T, C, 3) tangent color gradients of values (T, C) at points (T, 3) with unit normals (T, 3), from the
    neighbour indices (T, k) (each row without the point itself), by the damped least squares of the module."""
    arm = points[neighbors] - points[:, None, :]                                   # (T, k, 3)
    dv = values[neighbors] - values[:, None, :]                                    # (T, k, C)
    moment = np.einsum("tki,tkj->tij", arm, arm)                                   # (T, 3, 3)
    scale = np.trace(moment, axis1=1, axis2=2) / 3.0
    scale = np.where(scale > 0, scale, 1.0)
    system = moment + NORMAL_DAMPING * scale[:, None, None] * np.einsum("ti,tj->tij", normals, normals)
    system += 1e-9 * scale[:, None, None] * np.eye(3)
    rhs = np.einsum("tki,tkc->tic", arm, dv)                                       # (T, 3, C)
    grad = np.linalg.solve(system, rhs).transpose(0, 2, 1)                         # (T, C, 3)
    along = np.einsum("tci,ti->tc", grad, normals)
    return grad - along[:, :, None] * normals[:, None, :]


def target_color_field(tgt, mode: str) -> ColorField | None:
    """The target's ColorField for `mode`, computed once and kept in tgt.color_fields; None without colors."""
    if tgt.colors is None:
        return None
    cached = tgt.color_fields.get(mode)
    if cached is not None:
        return cached
    values = color_values(tgt.colors, mode)
    usable = tgt.usable_index
    k = min(GRADIENT_NEIGHBORS + 1, len(usable))
    _, j = tgt.tree.query(tgt.points, k=k, workers=query_workers(len(tgt.points)))
    j = usable[np.asarray(j).reshape(len(tgt.points), k)]
    own = j == np.arange(len(tgt.points))[:, None]
    # drop the point itself (first, or wherever a duplicate put it); keep k - 1 neighbours per row
    order = np.argsort(own, axis=1, kind="stable")[:, : k - 1]
    neighbors = np.take_along_axis(j, order, axis=1)
    gradients = color_gradients(tgt.points, tgt.normals, values, neighbors)
    norms = np.linalg.norm(gradients, axis=2)                                      # (T, C)
    positive = norms[norms > 0]
    median = float(np.median(positive)) if len(positive) else 0.0
    field = ColorField(values, gradients, norms, median)
    tgt.color_fields[mode] = field
    return field


def gain_offset(source_values: np.ndarray, target_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C,) gain g and offset o with g c_s + o matching the target's median and MAD, per channel, from the
    matched pairs' colors (P, C) on both sides."""
    med_s, med_t = np.median(source_values, axis=0), np.median(target_values, axis=0)
    mad_s = MAD_SIGMA * np.median(np.abs(source_values - med_s), axis=0)
    mad_t = MAD_SIGMA * np.median(np.abs(target_values - med_t), axis=0)
    gain = np.where(mad_s > 1e-9, mad_t / np.maximum(mad_s, 1e-12), 1.0)
    gain = np.clip(gain, *GAIN_LIMITS)
    return gain, med_t - gain * med_s


def color_residuals(field: ColorField, tgt_points: np.ndarray, target_index: np.ndarray, source_values: np.ndarray,
                    moved: np.ndarray) -> np.ndarray:
    """(P, C) color residuals c_s - C_t(p) of pairs (target point target_index (P,), source colors (P, C) already
    corrected for gain and offset, deformed source points moved (P, 3))."""
    offset = moved - tgt_points[target_index]
    return source_values - field.values[target_index] - np.einsum("pci,pi->pc", field.gradients[target_index], offset)


def color_agreement(residuals: np.ndarray, scale: float) -> np.ndarray:
    """(P,) Welsch weights exp(-|r|²/2s²) of color residuals (P, C) (summed over the channels)."""
    return np.exp(-0.5 * (residuals ** 2).sum(axis=1) / scale ** 2)


def color_pairs(field: ColorField, tgt_points: np.ndarray, target_index: np.ndarray, source_index: np.ndarray,
                source_values: np.ndarray, pair_weight: np.ndarray, residuals: np.ndarray | None, weight: float,
                kernel_scale: float | None):
    """The photometric pairs as point-to-plane pairs (one per pair and channel): (pair_point (P C,), targets c'
    (P C, 3), directions d̂ (P C, 3), plane weights α' (P C,)), for a PointPairTerm of their own or appended to the
    data term's pairs (one point Jacobian for both), and how many pairs have a usable row.

    target_index, source_index (P,): each pair's target point and data point; source_values (P, C) the source
    colors after gain and offset; pair_weight (P,) the geometric pair weights; residuals (P, C) the color residuals
    at the current deformation (color_residuals; needed with a kernel); weight the color_weight; kernel_scale the
    Welsch scale on the color residual (None: no kernel).
    """
    channels = field.values.shape[1]
    grads = field.gradients[target_index]                                          # (P, C, 3)
    norms = field.norms[target_index]                                              # (P, C)
    # the channels share the weight: rgb mode weighs as much in total as luminance mode
    w = np.repeat((weight / (channels * field.median_norm ** 2)) * pair_weight, channels).reshape(-1, channels)
    if kernel_scale is not None:
        w = w * color_agreement(residuals, kernel_scale)[:, None]
    usable = (norms > FLAT_FRACTION * field.median_norm) & (w > 0)
    safe = np.where(usable, norms, 1.0)
    direction = grads / safe[:, :, None]
    shift = (source_values - field.values[target_index]) / safe
    targets = tgt_points[target_index][:, None, :] + direction * shift[:, :, None]
    alpha = np.where(usable, w * norms ** 2, 0.0)
    count = len(target_index) * channels
    return ((np.repeat(source_index, channels), targets.reshape(count, 3), direction.reshape(count, 3), alpha.ravel()),
            int(np.any(usable, axis=1).sum()))


def color_term(field: ColorField, tgt_points: np.ndarray, target_index: np.ndarray, source_index: np.ndarray,
               source_values: np.ndarray, pair_weight: np.ndarray, moved: np.ndarray, rest, nodes_of, weights_of,
               num_nodes: int, weight: float, kernel_scale: float | None):
    """The photometric pairs (color_pairs) as a PointPairTerm of their own over the data points rest (U, 3) with
    blend nodes_of, weights_of (U, K), and how many pairs it kept; moved (P, 3) the pairs' deformed source points."""
    residuals = color_residuals(field, tgt_points, target_index, source_values, moved)
    (pair_point, targets, directions, alpha), pairs = color_pairs(
        field, tgt_points, target_index, source_index, source_values, pair_weight, residuals, weight, kernel_scale)
    term = PointPairTerm(rest, nodes_of, weights_of, pair_point, targets, directions, alpha, np.zeros(len(alpha)),
                         num_nodes)
    return term, pairs
