"""The global pass: a solve checked against geodesic descriptor matches (solver.geodesic_match) and, where they
disagree, solved again guided by them, then polished; the guided result is kept when it covers the target better.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .correspondence import forward_matches
from .geodesic_match import ANCHOR_CANDIDATES, GeodesicMatches, geodesic_matches, geodesic_sides, spread_sample
from .graph import DeformationGraph
from .params import RegistrationParams
from .pipeline import Guides, Solve, deform_level, level_schedule, solve_levels
from .progress import GUIDED_END, scaled
from .result import Progress
from .source import PreparedSource
from .spatial import query_workers
from .target import PreparedTarget, thin

DISAGREEMENT_DISTANCE = 0.1
"""A geodesic match this far (fraction of the source diagonal) from the registered position disagrees."""
DISAGREEMENT_SHARE = 0.02
MIN_DISAGREEING = 5
"""A guided solve runs when more than DISAGREEMENT_SHARE of the sampled points, and at least MIN_DISAGREEING,
disagree."""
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
COVERAGE_SURFACE_SAMPLES = 20000
"""Points on a mesh source's triangles added to its vertices in the coverage score (uniform per triangle)."""
COVERAGE_TARGET_POINTS = 20000
"""The coverage score measures from at most this many usable target points (a fixed subset)."""
GUIDED_MARGIN = 0.8
"""The guided solve is kept when its coverage score is below this x the first solve's (the ratio measured 0.3
on swapped legs, 2 on a cropped target where the guided solve is worse)."""


def global_pass(src: PreparedSource, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
                params: RegistrationParams, first: Solve, progress) -> tuple[Solve, dict]:
    """Check `first` against geodesic matches; where they disagree, solve again guided by them.

    Returns the solve kept and a report: anchors, guides (sampled points that found a geodesic match),
    disagreement (the share of the sampled points whose geodesic match lies over DISAGREEMENT_DISTANCE
    from where `first` put them), guided_solve, kept ("first" or "guided"), and, when the guided solve
    ran, its steps and the two coverage scores (_coverage_score).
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
    off = int(np.sum(np.linalg.norm(deformed[guides.source_index] - guides.points, axis=1) > DISAGREEMENT_DISTANCE))
    report["disagreement"] = off / samples
    if off < max(MIN_DISAGREEING, DISAGREEMENT_SHARE * samples):
        return first, report
    polish = params.guided_polish_stages > 0
    second = solve_levels(src, tgt, graphs, landmarks, Guides(guides.source_index, guides.points, GUIDE_WEIGHT),
                          params, scaled(progress, 0.0, GUIDED_END if polish else 1.0, phase="guided"))
    if polish:
        guided_steps = second.iterations
        second = _polish(src, tgt, graphs, landmarks, params, second,
                         scaled(progress, GUIDED_END, 1.0, phase="polish"))
        report["polish_iterations"] = second.iterations - guided_steps
    surface = _SurfaceSample.of(src.faces)
    score_first = _coverage_score(surface.points(deformed), tgt)
    score_second = _coverage_score(surface.points(second.transforms.apply(src.points, graph.point_nodes,
                                                                          graph.point_weights)), tgt)
    report.update(guided_solve=True, guided_iterations=second.iterations, score_first=score_first,
                  score_guided=score_second)
    timings = dict(first.timings)
    for key, value in second.timings.items():
        timings["guided_" + key] = value
    kept = second if score_second < GUIDED_MARGIN * score_first else first
    report["kept"] = "guided" if kept is second else "first"
    return Solve(kept.transforms, kept.history, kept.iterations, kept.converged, timings, kept.color), report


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
    _, anchor_tgt = cKDTree(tgt_side.points).query(matches.points[src_side.index[anchor_src]], k=1)
    return geodesic_matches(src_side, tgt_side, anchor_src, anchor_tgt, queries), len(queries)


@dataclass(frozen=True)
class _SurfaceSample:
    """COVERAGE_SURFACE_SAMPLES fixed points on a mesh's triangles: face ids (S,) and barycentric weights (S, 3);
    none for a point cloud."""

    faces: np.ndarray | None
    face: np.ndarray | None = None
    bary: np.ndarray | None = None

    @classmethod
    def of(cls, faces: np.ndarray | None) -> _SurfaceSample:
        if faces is None or not len(faces):
            return cls(None)
        rng = np.random.default_rng(0)
        return cls(faces, rng.integers(0, len(faces), COVERAGE_SURFACE_SAMPLES),
                   rng.dirichlet(np.ones(3), COVERAGE_SURFACE_SAMPLES))

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """The vertices (N, 3) followed by the sample points on the triangles they span."""
        if self.faces is None:
            return vertices
        return np.concatenate([vertices, np.einsum("sk,skd->sd", self.bary, vertices[self.faces[self.face]])])


def _coverage_score(surface: np.ndarray, tgt: PreparedTarget) -> float:
    """Mean distance (capped at COVERAGE_CAP) from the usable target points to the deformed source surface
    (points (P, 3): its vertices plus, for a mesh, fixed points on its triangles — _SurfaceSample — so a coarse
    source is not charged for its vertex spacing): a part left on the wrong target part leaves target points
    unexplained and raises it. The other direction is not counted: on a partial target the source has parts
    with no counterpart."""
    usable = tgt.usable_index[thin(len(tgt.usable_index), COVERAGE_TARGET_POINTS)]
    backward, _ = cKDTree(surface).query(tgt.points[usable], k=1, workers=query_workers(len(usable)))
    return float(np.minimum(backward, COVERAGE_CAP).mean())
