"""The frame stiffness raised with the noise of the frames, measured on the first frame's fit.

Noisy frames want a stiffer ARAP than clean ones: the data term of a noisy point cloud pulls the surface
towards its noise, and a soft graph follows it (bench/SEQUENCES.md: with 0.5 % noise, frame stiffness 0.1 -> 0.3
takes the crane from 0.288 to 0.239 % and the gallop from 1.163 to 1.066, while on clean meshes 0.3 is worse).
The noise is read off the first frame, once its pair registration has converged: the robust standard deviation
of the point-to-plane offsets of its data pairs,

    σ = 1.4826 median_p |n_pᵀ (f(v_p) - c_p)|          (fraction of the template's diagonal)

(0.0012-0.0013 for points resampled from the surface with 0.1 % noise, 0.0023 / 0.0036 / 0.005 for Gaussian noise
of 0.25 / 0.5 / 1 % of the diagonal per coordinate, on the crane, gallop and cow alike: nearest-neighbour matches
pick the closer of the noisy points, so σ grows slower than the noise; about 0 when frame 0 is the template
itself, so with no template given, or an urshape, which keeps frame 0's points, σ is measured on frame 1's fit
instead, as solver.sequence.tracker.TEMPLATE_NOISE_SHARE x its offsets' σ, and the raised stiffness applies from frame
2 on; an urshape also holds frame 1's points where frame 0 has none, whose offsets are about 0, so σ reads low
there), and the frame stiffness rises linearly in σ from NOISE_CLEAN to NOISE_NOISY,

    λ = λ_0 (1 + (NOISE_MAX_FACTOR - 1) clip((σ - NOISE_CLEAN) / (NOISE_NOISY - NOISE_CLEAN), 0, 1))

with λ_0 the registration's stiffness_end. Measured (`python -m bench.sequences --variants noise --noise N
--params '{"tracking_stiffness": λ}'`, mean error % crane / gallop / cow, λ = 0.1 / 0.2 / 0.3 / 0.6):

- 0.25 % noise: crane 0.169 / 0.160 / 0.157 / 0.160, gallop 0.801 / 0.746 / 0.819 / 0.861, cow 1.765 / 1.753 /
  1.769 / 1.892 (the ramp takes ~0.18);
- 0.5 %: crane 0.288 / 0.255 / 0.239 / 0.223, gallop 1.163 / 1.021 / 1.066 / 1.219,
  cow 1.806 / 1.867 / 1.822 / (not run)
  (the ramp takes 0.3);
- 1 %: crane 0.628 / 0.513 / 0.473 / 0.436, gallop 2.322 / 2.283 / 1.913 / 2.338, cow 2.365 / 2.351 / 2.405 /
  2.365 (capped at 0.3: the gallop's fast legs want no more);
- 0.1 %: σ is below NOISE_CLEAN, λ stays 0.1 (at 0.111 the cow went from 1.594 to 1.682 %).

With no template (`--variants noise_self`: frame 0's noisy points are the template, measured against their own
ground truth, so every frame's error holds the template's noise, 0.80 % at 0.5 % noise, 0.40 % at 0.25 %), at
λ = 0.1 / 0.2 / 0.3 / 0.6 and with the rule:

- 0.5 %: crane 0.881 / 0.852 / 0.846 / 0.838, gallop 1.888 / 1.891 / 1.915 / 1.980, cow 1.790 / 1.718 / 1.767 /
  1.920 (means 1.520 / 1.487 / 1.509 / 1.579); the rule (σ 0.0024-0.0031, λ 0.19-0.25): 0.856 / 1.966 / 1.760,
  mean 1.527 (the gallop is chaotic here: 1.865 at λ 0.194, 1.966 at 0.199);
- 0.25 %: crane 0.453 / 0.445 / 0.442 / 0.442, gallop 1.229 / 1.113 / 1.124 / 1.285, cow 1.564 / 1.616 / 1.541 /
  1.533 (means 1.082 / 1.058 / 1.036 / 1.087); the rule (σ 0.0018-0.0020, λ 0.14-0.16): 0.448 / 1.122 / 1.562,
  mean 1.044.
"""
from __future__ import annotations

import numpy as np

from ..deformation import NodeTransforms
from ..energies.data import PointPairTerm
from ..pipeline import ROBUST_ARAP_MAX_STIFFNESS

NOISE_CLEAN = 0.0014
"""σ (fraction of the diagonal) up to which frames count as clean (λ = λ_0): sampling and curvature alone leave
0.0012-0.0013 (points resampled from the surface, with 0.1 % noise)."""
NOISE_NOISY = 0.0036
"""σ at which the frame stiffness reaches NOISE_MAX_FACTOR x λ_0 (0.5 % noise per coordinate)."""
NOISE_MAX_FACTOR = 3.0
"""The frame stiffness is at most this x λ_0 (0.3: the best or near it at 0.5 % and 1 % noise on the gallop; the
crane alone would take more)."""
MIN_POINTS_PER_NODE = 3.0
"""σ is measured only on a frame with at least this many points per graph node: with about as many nodes as points
the fit follows the noise and the offsets vanish (measured: noisy 642-point spheres on a 642-node graph read σ
1.5e-5 for 0.14 % noise; the benchmark sequences have 8-31 points per node)."""
MAD_TO_SIGMA = 1.4826
"""median |x| of a zero-mean Gaussian x, times this, is its standard deviation."""


def residual_noise(term: PointPairTerm, transforms: NodeTransforms) -> float:
    """σ of a converged data term's point-to-plane offsets (robust: 1.4826 x the median absolute offset) over its
    geometric pairs with a plane weight (forward and symmetric; not the photometric pairs); 0 for a term without such
    pairs (e.g. point_to_plane_weight 0).

    Besides the noise, σ holds what the fit leaves (misfit, sampling: NOISE_CLEAN) and depends a little on the
    target's density; the thresholds were calibrated with the default 3000 data points on 3k-10k-point frames."""
    geometric = term.plane_weight > 0
    if term.photometric is not None:        # the photometric pairs' offsets are along color gradients, not normals
        geometric &= ~term.photometric
    offsets = np.abs(term.plane_offsets(transforms))[geometric]
    return float(MAD_TO_SIGMA * np.median(offsets)) if len(offsets) else 0.0


def noise_measurable(target, graph) -> bool:
    """Whether a frame (a solver.target.PreparedTarget) has enough points for the graph's fit not to follow its
    noise (MIN_POINTS_PER_NODE)."""
    return len(target.usable_index) >= MIN_POINTS_PER_NODE * graph.num_nodes


def stiffness_for_noise(base: float, noise: float) -> float:
    """The frame stiffness for frames whose first fit left point-to-plane noise σ = `noise`: `base` raised by the
    ramp above, but not past ROBUST_ARAP_MAX_STIFFNESS when `base` is at most that (a raise must not switch the
    refinement's robust ARAP off, solver.sequence.refine.robust_edge_weights)."""
    ramp = np.clip((noise - NOISE_CLEAN) / (NOISE_NOISY - NOISE_CLEAN), 0.0, 1.0)
    raised = base * (1.0 + (NOISE_MAX_FACTOR - 1.0) * ramp)
    if base <= ROBUST_ARAP_MAX_STIFFNESS:
        raised = min(raised, ROBUST_ARAP_MAX_STIFFNESS)
    return float(raised)
