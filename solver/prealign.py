"""Rigid pre-alignment: a few rigid ICP steps, each solved in closed form (Horn 1987).

Two starts are tried, the source as given and the source moved onto the target's
centroid, and the one whose trimmed match distance ends lower is kept. With landmarks,
Horn's solution on the landmark pairs is the start and the landmarks stay in every fit.

Without landmarks, and when asked, an orientation search follows (search_orientation): more starts, from
orientation_search (ORIENTATION_STARTS rotations spread over SO(3), the best few by trimmed distance) and from
solver.orientation's RANSAC over local-descriptor matches, each refined like the two starts. A trimmed distance
cannot tell a body from the same body turned 180° (both fit about as well), so among the results within
SCORE_MARGIN of the lowest trimmed distance the one with the highest descriptor consensus
(solver.orientation.OrientationCues.consensus) wins, and it replaces the given orientation's result only when it is
another orientation (ROTATION_SEPARATION away) with clearly more consensus (MIN_CONSENSUS, CONSENSUS_MARGIN,
CONSENSUS_SIGNIFICANCE): a shape turned by any angle, lying down or upside down is found, and inputs given roughly
aligned keep the given orientation's result.
"""
from __future__ import annotations

import numpy as np

from .orientation import orientation_cues, ransac_hypotheses, rotation_angle
from .rigid import horn_rigid
from .spatial import KDTree, query_workers
from .target import PreparedTarget, thin

RIGID_SAMPLE = 5000
"""Source points used by rigid ICP (a fixed subsample)."""
RIGID_TARGET_SAMPLE = 20000
"""Target points rigid ICP matches against: far-away queries into a big KD-tree are slow, and a
rigid fit needs no more."""
TRIM_QUANTILE = 0.8
"""Each rigid step fits the closest 80% of the matches (a trimmed ICP)."""
RIGID_TOLERANCE = 1e-7
"""Stop when the step moves points by less than this (fraction of the diagonal)."""
ORIENTATION_STARTS = 64
"""Rotations the orientation search starts from (super-Fibonacci samples of SO(3): any rotation is within 58° of
one, half of them within 31°)."""
SCREEN_SOURCE, SCREEN_TARGET, SCREEN_STEPS = 400, 4000, 8
"""Each searched start runs SCREEN_STEPS rigid ICP steps of SCREEN_SOURCE source points against SCREEN_TARGET
target points."""
REFINED_STARTS = 2
"""The searched starts with the lowest screened distances compared with the given orientation's result."""
COMPARE_SOURCE, COMPARE_TARGET, COMPARE_STEPS = 1500, 6000, 20
"""The candidates are refined and compared on these samples (the given result scored on them as it is); only the
one kept is refined on the full samples."""
SETTLED_FIT = 1.0
"""The orientation search is left out when the given orientation's rigid fit is settled: every sampled source point
within this x the target's own spacing of it (settled_fit), i.e. the same surface in the same place (a sequence's
template onto its clean frame 0 fits at 0, onto its noisy frame 0 at 0.5-0.6). The largest distance, not the trimmed
score: a turned copy of a shape can fit most of its points as closely (a tessellation that maps onto itself under
the turn, an outline symmetric but for features on a fifth of the surface), but not those features. Deformed
targets keep the search (crane 0-5, cow 1-3). Without colors the global matching is left out too
(global_matching.skipped_report); with colors it runs: a settled fit can be slid along the surface (a textured sphere
spun along itself), which only its color guides see."""
CLOUD_GAP_NEIGHBOURS = 16
CLOUD_GAP_SCALE = 3.0
"""On a point-cloud target (and on a mesh matched through a thinned sample of its vertices) each source point's
distance is measured against the sample's spacing or CLOUD_GAP_SCALE x the widest nearest-neighbour gap among its
CLOUD_GAP_NEIGHBOURS nearest target points, whichever is larger: points sampled at random on a surface (and noisy)
leave gaps several spacings wide, and denser and sparser parts of a scan leave gaps of their own sizes. Measured
with that gap alone (scale 1; the benchmark sequences' frame 0 resampled as clouds of as many points with 0-1 %
noise, the test suite's bumpy bar as clouds of its vertex count with 0-1 % noise, and the bar with 30 % of its
length sampled 5x sparser): the same surface in the same place at most 2.62 (so a fit of 0.87), the same clouds
turned 90 or 180 degrees at least 4.46 where the search finds the turn (fit 1.49) and 6.0 on the uneven bar, whose
turn a single gap quantile over the whole cloud had taken as settled."""
SCORE_MARGIN = 1.3
"""Results whose trimmed distance is within this x the lowest compete on consensus."""
CONSENSUS_MARGIN = 1.3
CONSENSUS_SIGNIFICANCE = 4.0
MIN_CONSENSUS = 0.06
ROTATION_SEPARATION = 30.0
"""Another orientation (at least ROTATION_SEPARATION degrees from the given one's result) replaces it when its
consensus is at least MIN_CONSENSUS and CONSENSUS_MARGIN x the given one's, and the difference is significant:
with k_1 and k_0 the samples that agree with each, k_1 - k_0 >= CONSENSUS_SIGNIFICANCE sqrt(k_1 + k_0) (a Poisson
count's noise). The best of many hypotheses gathers more than its share by chance: on the benchmark's synthetic
articulated bar, whose descriptors say little, a turned hypothesis had 0.053 against the given 0.027 (z = 4.2)."""


def rigid_icp(points: np.ndarray, target: PreparedTarget, iterations: int,
              landmarks: tuple[np.ndarray, np.ndarray] | None = None, landmark_weight: float = 10.0,
              search: bool = False):
    """Rigid transform (R (3, 3), t (3,)) taking points (N, 3) onto the target, the steps taken, and the
    orientation search's report (search_orientation's, with settled False and fit, the given orientation's largest
    distance over the target's spacing or, on a point cloud, its local gaps (settled_fit; absent when the floor is
    0); {"kept": "given", "settled": True, "fit", "turned_deg": 0} when that fit is within SETTLED_FIT and the search
    is left out; {} when it did not run: `search` off, landmarks given or no iterations)."""
    sample = points[thin(len(points), RIGID_SAMPLE)]
    usable = target.points[target.usable_index]
    target_points = usable[thin(len(usable), RIGID_TARGET_SAMPLE)]
    target_tree = KDTree(target_points)
    if landmarks is not None and len(landmarks[0]) >= 3:
        lm_src, lm_tgt = points[landmarks[0]], landmarks[1]
        starts = [horn_rigid(lm_src, lm_tgt)]
    else:
        lm_src = lm_tgt = None
        tgt_centroid = usable.mean(axis=0)
        starts = [(np.eye(3), np.zeros(3)), (np.eye(3), tgt_centroid - sample.mean(axis=0))]
    best = None
    for rot, trans in starts:
        rot, trans, steps, score = _icp_from(sample, target_points, target_tree, rot, trans, iterations, lm_src,
                                             lm_tgt, landmark_weight)
        if best is None or score < best[3]:
            best = (rot, trans, steps, score)
    if not search or lm_src is not None or iterations == 0:
        return best[0], best[1], best[2], {}
    thinned = target.faces is None or len(target_points) < len(usable)     # matched as points
    fit = settled_fit(sample @ best[0].T + best[1], target_points, target_tree, cloud=thinned)
    if fit is not None and fit <= SETTLED_FIT:
        return best[0], best[1], best[2], {"kept": "given", "settled": True, "fit": fit, "turned_deg": 0.0}
    searched, report = search_orientation(points, usable, best[:2])
    report["settled"] = False
    if fit is not None:
        report["fit"] = fit
    if searched is not None:
        given_rotation = best[0]
        best = _icp_from(sample, target_points, target_tree, *searched, iterations, None, None, 0.0)
        report["turned_deg"] = rotation_angle(best[0], given_rotation)
    return best[0], best[1], best[2], report


def settled_fit(moved: np.ndarray, target_points: np.ndarray, tree: KDTree, cloud: bool = False) -> float | None:
    """The largest distance from the fitted sample points moved (S, 3) to target_points (M, 3) (tree: their KD-tree),
    each over its floor: the target's sampling_floor, and on a point cloud (cloud) at least CLOUD_GAP_SCALE x the
    widest nearest-neighbour gap among the point's CLOUD_GAP_NEIGHBOURS nearest target points. None when the
    sampling floor is 0 (fewer than 2 distinct target points)."""
    gaps = nearest_gaps(target_points, tree)
    floor = _trimmed_spacing(gaps)
    if floor <= 0:
        return None
    if not cloud:
        dist, _ = tree.query(moved, k=1, workers=query_workers(len(moved)))
        return float(np.max(dist)) / floor
    k = min(CLOUD_GAP_NEIGHBOURS, len(target_points))
    dist, idx = tree.query(moved, k=k, workers=query_workers(len(moved)))
    dist, idx = dist.reshape(len(moved), k), idx.reshape(len(moved), k)
    local = np.maximum(floor, CLOUD_GAP_SCALE * gaps[idx].max(axis=1))
    return float(np.max(dist[:, 0] / local))


def nearest_gaps(target_points: np.ndarray, tree: KDTree) -> np.ndarray:
    """(M,) the distance from each of target_points (M, 3) to its nearest other one (tree: their KD-tree; 0 for a
    duplicate point, nothing when M < 2)."""
    if len(target_points) < 2:
        return np.zeros(len(target_points))
    dist, _ = tree.query(target_points, k=2, workers=query_workers(len(target_points)))
    return dist[:, 1]


def _trimmed_spacing(gaps: np.ndarray) -> float:
    nearest = np.sort(gaps)
    nearest = nearest[nearest > 0]
    if not len(nearest):
        return 0.0
    return float(np.mean(nearest[: max(1, int(TRIM_QUANTILE * len(nearest)))]))


def sampling_floor(target_points: np.ndarray, tree: KDTree) -> float:
    """The trimmed mean (TRIM_QUANTILE) distance from each of target_points (M, 3) to its nearest other one (tree:
    their KD-tree), duplicates left out: the spacing of the target's sample (0 when it has no two distinct
    points)."""
    return _trimmed_spacing(nearest_gaps(target_points, tree))


def search_orientation(points: np.ndarray, target_points: np.ndarray,
                       given: tuple[np.ndarray, np.ndarray]) -> tuple[tuple[np.ndarray, np.ndarray] | None, dict]:
    """Another orientation for points (N, 3) on target_points (M, 3) than the given rigid result (R, t), when local
    shape clearly prefers it (the module's docstring), or None; and the report: kept ("given" or "searched"), the
    descriptor consensus of the given and of the kept orientation, the angle turned (0 here: the caller measures it
    after refining), the candidates compared."""
    cues = orientation_cues(points, target_points)
    small = points[thin(len(points), COMPARE_SOURCE)]
    small_target = target_points[thin(len(target_points), COMPARE_TARGET)]
    small_tree = KDTree(small_target)
    compared = [_icp_from(small, small_target, small_tree, *given, 0, None, None, 0.0)]
    for rot, trans in orientation_search(points, target_points) + ransac_hypotheses(cues):
        compared.append(_icp_from(small, small_target, small_tree, rot, trans, COMPARE_STEPS, None, None, 0.0))
    consensus = [cues.consensus(rot, trans) for rot, trans, _, _ in compared]
    lowest = min(score for *_, score in compared)
    eligible = [i for i, (*_, score) in enumerate(compared) if score <= SCORE_MARGIN * lowest]
    winner = max(eligible, key=lambda i: (consensus[i], -i))
    report = {"kept": "given", "consensus_given": consensus[0], "consensus_kept": consensus[0], "turned_deg": 0.0,
              "candidates": len(compared)}
    turned = rotation_angle(compared[winner][0], compared[0][0])
    if not _clearly_better(consensus[winner], consensus[0], len(cues.source), turned):
        return None, report
    report.update(kept="searched", consensus_kept=consensus[winner])
    return compared[winner][:2], report


def _clearly_better(winner: float, given: float, samples: int, turned: float) -> bool:
    """Whether a consensus `winner` (a share of `samples`) of an orientation `turned` degrees from the given one
    beats the given one's `given` by the margins documented at ROTATION_SEPARATION."""
    k_win, k_given = winner * samples, given * samples
    return (turned >= ROTATION_SEPARATION and winner >= max(MIN_CONSENSUS, CONSENSUS_MARGIN * given)
            and k_win - k_given >= CONSENSUS_SIGNIFICANCE * np.sqrt(k_win + k_given))


def orientation_search(points: np.ndarray, target_points: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The REFINED_STARTS best rigid transforms (R (3, 3), t (3,)) of a short trimmed ICP from each of
    ORIENTATION_STARTS rotations about the centroids, points (N, 3) onto target_points (M, 3), best first."""
    source = points[thin(len(points), SCREEN_SOURCE)]
    target = target_points[thin(len(target_points), SCREEN_TARGET)]
    tree = KDTree(target)
    centre_src, centre_tgt = source.mean(axis=0), target.mean(axis=0)
    screened = []
    for rot in uniform_rotations(ORIENTATION_STARTS):
        rot, trans, _, score = _icp_from(source, target, tree, rot, centre_tgt - rot @ centre_src, SCREEN_STEPS,
                                         None, None, 0.0)
        screened.append((score, rot, trans))
    screened.sort(key=lambda item: item[0])
    return [(rot, trans) for _, rot, trans in screened[:REFINED_STARTS]]


def uniform_rotations(n: int) -> np.ndarray:
    """(n, 3, 3) rotations spread evenly over SO(3), deterministic: super-Fibonacci samples of the unit quaternions
    (Alexa 2022, "Super-Fibonacci Spirals: Fast, Low-Discrepancy Sampling of SO(3)")."""
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, big_r = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2 * np.pi * s / phi, 2 * np.pi * s / psi
    w, x, y, z = r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=1)


def _icp_from(sample, target_points, target_tree, rot, trans, iterations, lm_src, lm_tgt, landmark_weight):
    steps = 0
    for steps in range(1, iterations + 1):  # noqa: B007 (the steps taken are read after the loop)
        moved = sample @ rot.T + trans
        dist, j = target_tree.query(moved, k=1, workers=query_workers(len(moved)))
        matched = target_points[j]
        keep = dist <= np.quantile(dist, TRIM_QUANTILE)
        p, q = sample[keep], matched[keep]
        w = np.ones(len(p))
        if lm_src is not None:
            p = np.vstack([p, lm_src])
            q = np.vstack([q, lm_tgt])
            w = np.concatenate([w, np.full(len(lm_src), landmark_weight * len(w) / max(len(lm_src), 1))])
        new_rot, new_trans = horn_rigid(p, q, w)
        change = np.abs(sample @ (new_rot - rot).T + (new_trans - trans)).max()
        rot, trans = new_rot, new_trans
        if change < RIGID_TOLERANCE:
            break
    moved = sample @ rot.T + trans
    dist, _ = target_tree.query(moved, k=1, workers=query_workers(len(moved)))
    score = float(np.mean(np.sort(dist)[: max(1, int(TRIM_QUANTILE * len(dist)))]))
    return rot, trans, steps, score
