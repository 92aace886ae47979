"""The global pass: a solve checked against geodesic descriptor matches (solver.geodesic_match) and, where they
disagree, solved again guided by them, then polished; the guided result is kept when it covers the target better.
"""
from __future__ import annotations

import numpy as np

from .color_guides import color_consistent_guides
from .correspondence import forward_matches
from .geodesic_match import ANCHOR_CANDIDATES, GeodesicMatches, geodesic_matches, geodesic_sides, spread_sample
from .graph import DeformationGraph
from .params import RegistrationParams
from .pipeline import Guides, Solve, color_weight, deform_level, level_schedule, solve_levels
from .progress import GUIDED_END, scaled
from .result import Progress
from .source import PreparedSource
from .spatial import KDTree, query_workers
from .target import PreparedTarget, closest_points_on_triangles, thin, vertex_face_table

DISAGREEMENT_DISTANCE = 0.1
"""A geodesic match this far (fraction of the source diagonal) from the registered position disagrees."""
NEAR_DISAGREEMENT_DISTANCE = 0.03
NEAR_DISAGREEMENT_SPREAD = 4.0
"""A geodesic match also disagrees when it lies over NEAR_DISAGREEMENT_DISTANCE from the registered position and
over NEAR_DISAGREEMENT_SPREAD x the median such gap of all the sampled points: most of a registration is right, so
that median measures how precise the geodesic matches are on this pair (0.001-0.012 of the diagonal between FAUST
meshes, 0.01-0.03 on point clouds and noisy or resampled targets), and a limb left 3-5 % off (FAUST 050-051, both
forearms) stands out of it, where the 0.1 bound misses it. For gaps spread like a half-normal, 4 medians is 2.7 σ:
0.7 % of right matches lie beyond, under DISAGREEMENT_SHARE."""
DISAGREEMENT_SHARE = 0.02
MIN_DISAGREEING = 5
"""A guided solve runs when more than DISAGREEMENT_SHARE of the sampled points, and at least MIN_DISAGREEING,
disagree (at DISAGREEMENT_DISTANCE, or else at the near bound)."""
GUIDE_SAMPLES = 200
"""Source points matched by geodesic descriptors (farthest-point sample)."""
GUIDE_WEIGHT = 0.1
"""Weight of the geodesic guides in the guided solve, relative to the data term; halved after every stage
(and, like the landmarks' weight, back at its start on each finer graph level)."""
RELIABLE_RESIDUAL = 0.01
"""A registered point is an anchor candidate when its match weight exceeds 1/2 and its residual is under this
(or twice the sample spacing, whichever is larger)."""
COVERAGE_CAP = 0.1
"""Distances are capped at this in the coverage score, so a few far outliers do not decide it."""
COVERAGE_TARGET_POINTS = 20000
"""The coverage score measures from at most this many usable target points (a fixed subset)."""
NOISE_FLOOR_SCALES = 2.0
"""The coverage score charges a target point only for its distance beyond this x the noise scale (_noise_scale):
the distance every fit leaves on a noisy target (or between a point sample and a surface) is no evidence for
either solve, and counted in full it pulls the ratio of two scores toward 1."""
EXPLAINED_SCALES = 8.0
EXPLAINED_SPACINGS = 2.0
"""A target point farther than this x the noise scale, and than this x the target's sample spacing, from both
solves' surfaces is explained by neither (an outlier the k-NN test kept, a part the source lacks): it is left out
of both scores, as it would count the same in each and pull their ratio toward 1."""
GUIDED_MARGIN = 0.8
"""The guided solve is kept when its coverage score is below this x the first solve's (swapped legs: 0.03-0.1,
against a noisy point cloud with 0-20 % outliers too; a cropped target, where the guided solve is worse: 2)."""
TIE_MARGIN = 1.1
"""... or when it covers the target about as well (its score below this x the first's) and agrees with the geodesic
matches where the first did not (at most half as many of them over DISAGREEMENT_DISTANCE away): the coverage
cannot tell two legs that both cover the target's legs apart from the same legs with their places swapped (gallop
6-9 as noisy points with 20 % outliers: a foot on the other foot's place, 1.79 % mean error, scored as the guided
0.78 %), the geodesic matches can."""
FACE_CHUNK = 4096
"""Target points per batch in the point-to-triangle distances (bounds the temporary arrays)."""


def skipped_report(orientation: dict, params: RegistrationParams, src: PreparedSource,
                   tgt: PreparedTarget) -> dict | None:
    """The report of a global matching left out after this rigid pre-alignment, or None when it must run.

    Left out ("skipped": "settled", the first solve kept, no guided solve, as the keys of a report of the check that
    ran say) when the rigid fit was settled (solver.prealign.settled_fit: every source point already lies on the
    target) and no colors are used. Then no part can lie on a wrong part of the target, and what the check could
    still find is a slide of the surface along itself (a spin of a sphere, a shape moved along its symmetry), which
    geodesics cannot see either: only the color guides can (a textured sphere spun along itself is settled, and its
    colors find the spin), so with colors the check runs."""
    if orientation.get("settled") and color_weight(params, src, tgt) == 0:
        return {"skipped": "settled", "kept": "first", "guided_solve": False}
    return None


def global_pass(src: PreparedSource, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
                params: RegistrationParams, first: Solve, progress) -> tuple[Solve, dict]:
    """Check `first` against geodesic matches; where they disagree, solve again guided by them.

    When colors are used (pipeline.color_weight) and params.color_guides, the matches a guided solve runs with are
    made color-consistent first (solver.color_guides); the check itself runs on the geodesic matches, so it decides
    as it does without colors, and a registration the check passes costs nothing more.

    Returns the solve kept and a report: anchors, guides (sampled points that found a geodesic match),
    disagreement (the share of the sampled points whose geodesic match lies over DISAGREEMENT_DISTANCE from where
    `first` put them), near_disagreement (the share over the near bound, when it was counted), disagreement_bound
    (the distance the guided solve was decided at), guided_solve, kept ("first" or "guided"), and, when the guided
    solve ran, its steps, the two coverage scores (coverage_scores) and the noise scale they were measured with,
    the guided result's own disagreement with the matches it was guided by (at the same bound), and with colors
    color_guides_moved (the share of the guides the colors moved) and color_disagreement (the share of the sampled
    points whose moved match lies over the bound from `first`; what the guided result's disagreement is compared
    with). The guided solve is kept when it covers the target clearly better (GUIDED_MARGIN), or about as well
    while agreeing with its matches (TIE_MARGIN).
    """
    graph = graphs[-1]
    if progress is not None:
        progress(Progress("global", 0, 1, 1, float("nan"), 0.0, level=len(graphs) - 1, num_levels=len(graphs)))
    deformed = first.transforms.apply(src.points, graph.point_nodes, graph.point_weights)
    guides, samples = _geodesic_guides(src, tgt, deformed, params)
    report: dict = {"anchors": guides.anchors, "guides": len(guides.source_index), "disagreement": 0.0,
                    "guided_solve": False, "kept": "first"}
    if len(guides.source_index) == 0:
        return first, report
    gaps = np.linalg.norm(deformed[guides.source_index] - guides.points, axis=1)
    wide = int(np.sum(gaps > DISAGREEMENT_DISTANCE))
    report["disagreement"] = wide / samples
    off, bound, near = disagreeing(gaps, samples, wide)
    if near:
        report["near_disagreement"] = off / samples
    if off == 0:
        return first, report
    report["disagreement_bound"] = bound
    if params.color_guides and color_weight(params, src, tgt) > 0:
        usable = tgt.usable_index
        guides, moved = color_consistent_guides(src.points, src.colors, tgt.points[usable], tgt.colors[usable],
                                                guides)
        off = int(np.sum(np.linalg.norm(deformed[guides.source_index] - guides.points, axis=1) > bound))
        report.update(color_guides_moved=moved, color_disagreement=off / samples)
    polish = params.guided_polish_stages > 0
    second = solve_levels(src, tgt, graphs, landmarks, Guides(guides.source_index, guides.points, GUIDE_WEIGHT),
                          params, scaled(progress, 0.0, GUIDED_END if polish else 1.0, phase="guided"))
    if polish:
        guided_steps = second.iterations
        second = _polish(src, tgt, graphs, landmarks, params, second,
                         scaled(progress, GUIDED_END, 1.0, phase="polish"))
        report["polish_iterations"] = second.iterations - guided_steps
    scores, noise = coverage_scores(tgt, src.faces, [deformed, second.transforms.apply(
        src.points, graph.point_nodes, graph.point_weights)])
    score_first, score_second = scores
    report.update(guided_solve=True, guided_iterations=second.iterations, score_first=score_first,
                  score_guided=score_second, noise_scale=noise)
    timings = dict(first.timings)
    for key, value in second.timings.items():
        timings["guided_" + key] = value
    guided_points = second.transforms.apply(src.points[guides.source_index], graph.point_nodes[guides.source_index],
                                            graph.point_weights[guides.source_index])
    guided_off = int(np.sum(np.linalg.norm(guided_points - guides.points, axis=1) > bound))
    report["guided_disagreement"] = guided_off / samples
    clearly = score_second < GUIDED_MARGIN * score_first
    alike = score_second < TIE_MARGIN * score_first and 2 * guided_off <= off
    kept = second if clearly or alike else first
    report["kept"] = "guided" if kept is second else "first"
    return Solve(kept.transforms, kept.history, kept.iterations, kept.converged, timings, kept.color), report


def disagreeing(gaps: np.ndarray, samples: int, wide: int | None = None) -> tuple[int, float, bool]:
    """(the number of disagreeing geodesic matches, the distance bound they were counted at, whether that is the
    near bound) from the gaps (G,) between the matches and the registered positions of the `samples` points
    sampled (`wide`: the count over DISAGREEMENT_DISTANCE, when the caller has it); the count is 0 when too few
    disagree for a guided solve. The bound is DISAGREEMENT_DISTANCE, or, when too few lie beyond it, the near
    bound: NEAR_DISAGREEMENT_DISTANCE or NEAR_DISAGREEMENT_SPREAD x the median gap, whichever is larger."""
    enough = max(MIN_DISAGREEING, DISAGREEMENT_SHARE * samples)
    off = int(np.sum(gaps > DISAGREEMENT_DISTANCE)) if wide is None else wide
    if off >= enough or not len(gaps):
        return (off if off >= enough else 0), DISAGREEMENT_DISTANCE, False
    bound = max(NEAR_DISAGREEMENT_DISTANCE, NEAR_DISAGREEMENT_SPREAD * float(np.median(gaps)))
    off = int(np.sum(gaps > bound))
    return (off if off >= enough else 0), bound, True


def _polish(src: PreparedSource, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
            params: RegistrationParams, guided: Solve, progress) -> Solve:
    """The softest params.guided_polish_stages stages of the finest graph's schedule again, from the guided solve's
    result and without its guides: they fixed the large-scale mistake (a limb on the wrong target part), but each
    is ~2 % off, and even at the weight they end with (halved every stage) they pull the surface off the data."""
    level = len(graphs) - 1
    schedule = level_schedule(params, level, len(graphs))[-params.guided_polish_stages:]
    polished = deform_level(src, tgt, graphs[level], guided.transforms, landmarks, params, progress, level,
                            len(graphs), schedule)
    return guided.then(polished, prefix="polish_")


def _geodesic_guides(src: PreparedSource, tgt: PreparedTarget, deformed: np.ndarray,
                     params: RegistrationParams) -> tuple[GeodesicMatches, int]:
    """Geodesic descriptor matches of up to GUIDE_SAMPLES spread source points, anchored on the reliable
    matches of `deformed` (N, 3); and the number of points sampled. No matches when fewer than
    ANCHOR_CANDIDATES points are reliable."""
    spacing = max(src.spacing, tgt.spacing)
    normals = np.zeros_like(deformed)  # anchors are judged by distance, weight and boundary, not by normals
    matches = forward_matches(tgt, np.arange(len(deformed)), deformed, normals,
                              params.model_copy(update={"max_normal_angle": 180.0}), spacing, None)
    residual = np.linalg.norm(deformed - matches.points, axis=1)
    reliable = (matches.weights > 0.5) & (residual < max(RELIABLE_RESIDUAL, 2 * spacing))
    usable = tgt.usable_index
    src_side, tgt_side = geodesic_sides(src.points, src.faces, tgt.points[usable],
                                        tgt.faces if len(usable) == len(tgt.points) else None)
    queries = spread_sample(src_side.points, GUIDE_SAMPLES)
    candidates = np.flatnonzero(reliable[src_side.index])  # positions in src_side
    if len(candidates) < ANCHOR_CANDIDATES:
        return GeodesicMatches(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 0), len(queries)
    anchor_src = candidates[spread_sample(src_side.points[candidates], ANCHOR_CANDIDATES)]
    _, anchor_tgt = KDTree(tgt_side.points).query(matches.points[src_side.index[anchor_src]], k=1)
    return geodesic_matches(src_side, tgt_side, anchor_src, anchor_tgt, queries), len(queries)


def coverage_scores(tgt: PreparedTarget, faces: np.ndarray | None, surfaces: list[np.ndarray],
                    points: int = COVERAGE_TARGET_POINTS) -> tuple[list[float], float]:
    """How well each deformed source (vertices (N, 3) of `surfaces`, on the source's faces (F, 3) or a point
    cloud's points when `faces` is None) explains the target, comparably: the mean over the usable target points
    (`points` of them at most, a fixed subset) of the distance to the surface beyond the noise floor,
    max(0, d - NOISE_FLOOR_SCALES x the noise scale), capped at COVERAGE_CAP; the points no surface explains
    (farther than EXPLAINED_SCALES noise scales and EXPLAINED_SPACINGS sample spacings from all of them) left out.
    A part left on the wrong target part leaves target points unexplained and raises the score; the noise, the
    outliers and what the source lacks count for no solve. Returns the scores and the noise scale.

    The other direction (source to target) is not counted: on a partial target the source has parts with no
    counterpart."""
    usable = tgt.usable_index[thin(len(tgt.usable_index), points)]
    points = tgt.points[usable]
    distances = np.stack([surface_distances(points, vertices, faces) for vertices in surfaces])
    nearest = distances.min(axis=0)
    noise = _noise_scale(nearest)
    explained = nearest <= max(EXPLAINED_SCALES * noise, EXPLAINED_SPACINGS * tgt.spacing)
    if not explained.any():
        return [0.0] * len(surfaces), noise
    charged = np.clip(distances[:, explained] - NOISE_FLOOR_SCALES * noise, 0.0, COVERAGE_CAP)
    return [float(x) for x in charged.mean(axis=1)], noise


def _noise_scale(distances: np.ndarray) -> float:
    """The scale σ of the target's noise (and of the gap between its samples and a surface) seen in the distances
    (P,) of its points to the surface that explains each best: their median is 0.674 σ for Gaussian noise across
    the surface (the median of a half-normal), and a wrong part, an outlier or a missing part moves the median
    little as long as most points are fitted."""
    return float(np.median(distances)) / 0.6745 if len(distances) else 0.0


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray | None) -> np.ndarray:
    """(P,) distance from points (P, 3) to the surface of vertices (N, 3) on faces (F, 3): to the closest point on
    the triangles around the vertex nearest each point (the nearest vertex itself when it is in no face); to the
    nearest vertex when `faces` is None (a point cloud)."""
    distance, nearest = KDTree(vertices).query(points, k=1, workers=query_workers(len(points)))
    if faces is None or not len(faces):
        return distance
    table = vertex_face_table(len(vertices), faces)
    for start in range(0, len(points), FACE_CHUNK):
        rows = slice(start, start + FACE_CHUNK)
        around = table[nearest[rows]]                                  # (C, D), -1 padded
        valid = around >= 0
        corners = faces[np.where(valid, around, 0)]                    # (C, D, 3)
        query = points[rows][:, None, :]
        closest, _ = closest_points_on_triangles(query, *(vertices[corners[..., k]] for k in range(3)))
        gap = np.where(valid, np.linalg.norm(closest - query, axis=2), np.inf).min(axis=1)
        distance[rows] = np.minimum(distance[rows], gap)
    return distance
