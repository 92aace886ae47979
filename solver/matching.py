"""One step's correspondences at the current deformation, and the point-pair terms built on them (data and
landmarks)."""
from __future__ import annotations

import numpy as np

from .correspondence import Matches, backward_matches, closest_on_target, forward_matches
from .energies import PointPairTerm
from .graph import DeformationGraph
from .source import PreparedSource
from .spatial import KDTree


def match(transforms, rest, rest_normals, nodes_of, weights_of, boundary, tgt, target_sample, params, spacing,
          moved=None, helper=None):
    """Forward (and, when on, backward) matches of the data points (U, 3) at the current deformation.

    moved  : the deformed data points (U, 3), if already computed (transforms.apply(rest, nodes_of, weights_of))
    helper : an executor with .submit (solver.sequence.parallel.Helper): the backward matches on its thread while
             this one finds the forward ones (the same matches)
    Returns the matches, with source_index local to the data points, and per-pair weights
    (P,): the match weight over the number of queries, times symmetric_weight for backward pairs.
    """
    if moved is None:
        moved = transforms.apply(rest, nodes_of, weights_of)
    moved_normals = transforms.rotate_normals(rest_normals, nodes_of, weights_of)
    local = np.arange(len(rest))
    tree = KDTree(moved)
    closest = closest_on_target(tgt, moved, params.surface_projection)
    symmetric = params.symmetric_weight > 0
    backward_args = (tgt, target_sample, local, moved, moved_normals, boundary, params, spacing, tree, closest[2])
    pending = helper.submit(backward_matches, *backward_args) if symmetric and helper is not None else None
    forward = forward_matches(tgt, local, moved, moved_normals, params, spacing, tree, closest)
    weight = forward.weights / max(len(local), 1)
    if not symmetric:
        return forward, weight
    backward = pending.result() if pending is not None else backward_matches(*backward_args)
    weight_back = backward.weights * params.symmetric_weight / max(len(target_sample), 1)
    return Matches.concatenate([forward, backward]), np.concatenate([weight, weight_back])


def pair_distances(transforms, rest, nodes_of, weights_of, matches: Matches) -> np.ndarray:
    """(P,) distances ‖f(v) - c‖ of the matched pairs at the current deformation."""
    i = matches.source_index
    return np.linalg.norm(transforms.apply(rest[i], nodes_of[i], weights_of[i]) - matches.points, axis=1)


def data_term(matches: Matches, pair_weight, rest, nodes_of, weights_of, num_nodes: int, plane_weight: float,
              point_weight: float, extra_planes=None) -> PointPairTerm:
    """Point-to-plane (x plane_weight) plus point-to-point (x point_weight) on the matches; pair_weight (P,) holds
    weight x normalization. extra_planes: (pair_point (E,), targets (E, 3), unit normals (E, 3), plane weights
    (E,)) more point-to-plane pairs on the same points (the photometric pairs, solver.photometric.color_pairs), in
    the same term: one point Jacobian for all."""
    if extra_planes is None:
        return PointPairTerm(rest, nodes_of, weights_of, matches.source_index, matches.points, matches.normals,
                             plane_weight * pair_weight, point_weight * pair_weight, num_nodes)
    pair_point, targets, normals, alpha = extra_planes
    plane = np.concatenate([plane_weight * pair_weight, alpha])
    point = np.concatenate([point_weight * pair_weight, np.zeros(len(alpha))])
    term = PointPairTerm(rest, nodes_of, weights_of, np.concatenate([matches.source_index, pair_point]),
                         np.concatenate([matches.points, targets]), np.concatenate([matches.normals, normals]),
                         plane, point, num_nodes)
    extra = np.concatenate([np.zeros(len(pair_weight), dtype=bool), np.ones(len(alpha), dtype=bool)])
    term.photometric = extra[(plane > 0) | (point > 0)]      # the pairs the term kept, as its constructor does
    return term


def landmark_term(landmarks, src: PreparedSource, graph: DeformationGraph, weight: float) -> PointPairTerm:
    """Point-to-point pull of the source vertices landmarks[0] (L,) onto the points landmarks[1] (L, 3), of total
    weight `weight`."""
    idx, pts = landmarks
    count = len(idx)
    return PointPairTerm(src.points[idx], graph.point_nodes[idx], graph.point_weights[idx], np.arange(count),
                         pts, np.zeros((count, 3)), np.zeros(count), np.full(count, weight / count), graph.num_nodes)


def final_matches(src: PreparedSource, tgt, graph: DeformationGraph, transforms, params) -> tuple[np.ndarray, Matches]:
    """The source's points deformed by `transforms` (N, 3) and each one's forward match on the target (the result's
    correspondence field)."""
    deformed = transforms.apply(src.points, graph.point_nodes, graph.point_weights)
    normals = transforms.rotate_normals(src.normals, graph.point_nodes, graph.point_weights)
    spacing = max(src.spacing, tgt.spacing)
    return deformed, forward_matches(tgt, np.arange(len(deformed)), deformed, normals, params, spacing,
                                     KDTree(deformed) if params.reject_many_to_one else None)
