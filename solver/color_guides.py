"""Color-consistent guides for the global matching: each geodesic guide moved to the nearby target point whose
colors around it look most like its source point's.

The geodesic descriptor matches (solver.geodesic_match) are only as precise as their anchors: on the textured
gallop 1→4 their median is 1.6 % of the diagonal off and 72 % of them are over 1 % (bench/COLOR.md), and a limb
guided by them ends turned or slid by about that much. When both inputs carry colors, each guide is moved, within
SEARCH_RADIUS of the geodesic match, to the target point whose color descriptor is closest to its source point's.

The descriptor is rotation-invariant. At each scale σ of DESCRIPTOR_SCALES it holds the Gaussian-weighted mean of
the luminance around p and the size of the luminance's weighted first moment (a smoothed gradient's norm):

    μ_σ(p) = Σ_i a_i k_i L_i / Σ_i a_i k_i,    g_σ(p) = ‖Σ_i a_i k_i (L_i - μ_σ)(x_i - p)‖ / (σ Σ_i a_i k_i),

with k_i = exp(-‖x_i - p‖² / 2σ²) and a_i the area sample i stands for (its AREA_NEIGHBOR-th neighbour's squared
distance), so that a mesh's uneven vertices and a point cloud's samples weigh alike. The luminance is
standardized on each input by its median and MAD, which removes a gain and an offset between them. Two
descriptors are compared by the squared differences over the dimensions, each in units of its spread over the
guides' source points.

A guide moves only where the colors say something: its new point must be closer in descriptor than the geodesic
match by MIN_GAIN. On a flat color every candidate looks alike and the geodesic match stays; when either input's
luminance is flat altogether (FLAT_LUMINANCE), or its descriptors do not vary over the guides, no guide moves.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree  # sparse_distance_matrix (pykdtree, solver.spatial's, has k-NN queries only)

from .geodesic_match import GeodesicMatches
from .kernels.windows import window_moments
from .photometric import MAD_SIGMA, color_values
from .target import thin

DESCRIPTOR_SCALES = (0.004, 0.008, 0.016, 0.03)
"""σ of the descriptor's Gaussian windows, in solver units (fractions of the source's diagonal)."""
WINDOW_SIGMAS = 2.5
"""The windows are cut at this many σ."""
SEARCH_RADIUS = 0.05
"""A guide moves at most this far from its geodesic match (solver units): a few times the geodesic matches'
typical error."""
MIN_GAIN = 1.0
"""A guide moves when its new point's descriptor distance is lower than the geodesic match's by at least this
(squared differences in units of each dimension's spread: 1 is one spread in one dimension)."""
AREA_NEIGHBOR = 8
DESCRIPTOR_POINTS = 20000
"""Each side's descriptors are measured on at most this many of its points (solver.target.thin)."""
WINDOW_SAMPLES = 600
"""A wide window sums over a thinned subset of the samples, about this many in each window."""
FLAT_SPREAD = 1e-3
"""A descriptor dimension whose spread over the guides' source points is below this (in standardized luminance)
is left out of the comparison."""
FLAT_LUMINANCE = 1e-3
"""A luminance spread below this (colors run from 0 to 1) is a flat color."""


def standardized_luminance(colors: np.ndarray) -> np.ndarray | None:
    """(N,) luminance of sRGB colors (N, 3), minus its median, over its spread: the MAD scaled to a standard
    deviation, or the standard deviation itself where over half the values are one (a white background); None
    when the luminance is flat (spread under FLAT_LUMINANCE): it says nothing about where a point lies."""
    luminance = color_values(colors, "luminance")[:, 0]
    median = float(np.median(luminance)) if len(luminance) else 0.0
    spread = MAD_SIGMA * float(np.median(np.abs(luminance - median))) if len(luminance) else 0.0
    if spread < FLAT_LUMINANCE:
        spread = float(np.std(luminance)) if len(luminance) else 0.0
    if spread < FLAT_LUMINANCE:
        return None
    return (luminance - median) / spread


class ColorSupport:
    """The samples descriptors are measured on: points (S, 3), their standardized luminance (S,) and areas (S,),
    a KD-tree over the points, and per scale the samples its windows sum over: all of them, or for a wide window
    a thinned subset of about WINDOW_SAMPLES per window (the window's mean does not need every sample)."""

    def __init__(self, points: np.ndarray, luminance: np.ndarray):
        """points (S', 3) and their standardized luminance (S',), thinned here to DESCRIPTOR_POINTS."""
        keep = thin(len(points), DESCRIPTOR_POINTS)
        self.points = points[keep]
        self.luminance = luminance[keep]
        self.tree = tree = cKDTree(self.points)
        k = min(AREA_NEIGHBOR + 1, len(self.points))
        distance = tree.query(self.points, k=[k])[0][:, 0]
        self.areas = np.maximum(distance ** 2, 1e-12)
        area = np.pi * float(self.areas.sum()) / AREA_NEIGHBOR  # the area: about k others within r_k
        self.windows = []
        for sigma in DESCRIPTOR_SCALES:
            per_window = len(self.points) * np.pi * (WINDOW_SIGMAS * sigma) ** 2 / max(area, 1e-12)
            self.windows.append((sigma, thin(len(self.points),
                                             int(np.ceil(len(self.points) * WINDOW_SAMPLES / per_window)))))

    def descriptors(self, centers: np.ndarray) -> np.ndarray:
        """(Q, 2 x len(DESCRIPTOR_SCALES)) descriptors (μ_σ, g_σ per scale) at centers (Q, 3), each window summed
        by the compiled kernel (solver.kernels.windows)."""
        out = np.zeros((len(centers), 2 * len(DESCRIPTOR_SCALES)))
        for s, (sigma, subset) in enumerate(self.windows):
            out[:, 2 * s:2 * s + 2] = window_moments(centers, self.points[subset], self.luminance[subset],
                                                     self.areas[subset], sigma, WINDOW_SIGMAS * sigma)
        return out


def color_consistent_guides(src_points: np.ndarray, src_colors: np.ndarray, tgt_points: np.ndarray,
                            tgt_colors: np.ndarray, guides: GeodesicMatches) -> tuple[GeodesicMatches, float]:
    """`guides` with each match moved to the target point within SEARCH_RADIUS whose color descriptor is closest
    to its source point's (when closer than the match's own by MIN_GAIN), and the share of the guides moved.

    src_points (N, 3), src_colors (N, 3): the source (guides.source_index indexes it); tgt_points (T, 3),
    tgt_colors (T, 3): the target's usable points; all in solver units, colors sRGB in [0, 1]."""
    src_luminance, tgt_luminance = standardized_luminance(src_colors), standardized_luminance(tgt_colors)
    if len(guides.source_index) == 0 or src_luminance is None or tgt_luminance is None:
        return guides, 0.0
    source, target = ColorSupport(src_points, src_luminance), ColorSupport(tgt_points, tgt_luminance)
    pairs = cKDTree(guides.points).sparse_distance_matrix(target.tree, SEARCH_RADIUS, output_type="ndarray")
    guide, candidate = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    nearby, candidate = np.unique(candidate, return_inverse=True)        # the target points within reach
    wanted = target.descriptors(np.vstack([guides.points, target.points[nearby]]))
    at_match, around = wanted[:len(guides.points)], wanted[len(guides.points):]
    own = source.descriptors(src_points[guides.source_index])                                   # (G, D)
    spread = own.std(axis=0)
    used = spread > FLAT_SPREAD                      # a dimension that does not vary over the guides says nothing
    if not used.any():
        return guides, 0.0
    own, around, at_match, spread = own[:, used], around[:, used], at_match[:, used], spread[used]
    cost = np.sum(((around[candidate] - own[guide]) / spread) ** 2, axis=1)
    order = np.lexsort((cost, guide))
    first = order[np.r_[True, guide[order][1:] != guide[order][:-1]]] if len(order) else order
    best_guide, best_candidate, best_cost = guide[first], candidate[first], cost[first]
    current = np.sum(((at_match[best_guide] - own[best_guide]) / spread) ** 2, axis=1)
    move = best_cost < current - MIN_GAIN
    points = guides.points.copy()
    points[best_guide[move]] = target.points[nearby[best_candidate[move]]]
    return GeodesicMatches(guides.source_index, points, guides.anchors), float(move.sum() / len(points))
