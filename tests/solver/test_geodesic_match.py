"""The global matching step: geodesic descriptors from anchor pairs (solver.geodesic_match), and the
registration's guided second solve when a part locked onto the wrong target part."""
import json

import numpy as np
import pytest
import trimesh
from scipy.sparse import csgraph

import solver
from solver.geodesic_match import (
    GEODESIC_MAX_POINTS,
    GeodesicSide,
    bridge_pieces,
    consistent_anchors,
    geodesic_matches,
    spread_sample,
)
from solver.global_matching import DISAGREEMENT_DISTANCE, NEAR_DISAGREEMENT_DISTANCE, disagreeing
from solver.graph import surface_graph

from .shapes import bend, bumpy_bar, error_percent, legged_body, legged_body_feet


def _sheet(n: int = 40) -> trimesh.Trimesh:
    """A flat n x n grid on [0, 1]^2 (z = 0), triangulated."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    vertices = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], axis=1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + n, i.ravel() + n + 1, i.ravel() + 1
    return trimesh.Trimesh(vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]),
                           process=False)


def _rolled(sheet: trimesh.Trimesh) -> np.ndarray:
    """The sheet rolled into half a cylinder along v: an exact isometry, far from rigid."""
    u, v = sheet.vertices[:, 0], sheet.vertices[:, 1]
    radius = 1 / np.pi
    return np.stack([radius * np.sin(u / radius), v, radius * (1 - np.cos(u / radius))], axis=1)


def test_consistent_anchors_drop_the_pairs_that_distort_distances():
    pts = np.random.default_rng(0).uniform(size=(20, 2))
    g = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    partner = np.arange(20)
    partner[[3, 11]] = partner[[11, 3]]  # two anchors matched to each other's partner
    kept = consistent_anchors(g, g[np.ix_(partner, partner)], 0.02)
    assert set(kept) == set(range(20)) - {3, 11}


def test_geodesic_matches_recover_an_isometric_roll():
    sheet = _sheet()
    target = _rolled(sheet)
    spacing = 1 / 39
    src = GeodesicSide.build(sheet.vertices, sheet.faces)
    tgt = GeodesicSide.build(target, sheet.faces)
    anchors = spread_sample(sheet.vertices, 32)  # exact pairs: the roll keeps vertex order
    queries = spread_sample(sheet.vertices, 200)
    found = geodesic_matches(src, tgt, anchors, anchors, queries)
    assert found.anchors == 32 and len(found.source_index) == len(queries)
    error = np.linalg.norm(found.points - target[found.source_index], axis=1)
    # graph geodesics overestimate diagonal paths; the match stays within about two grid steps
    assert error.mean() < 1.5 * spacing and error.max() < 4 * spacing


def test_geodesics_on_a_point_sample_follow_the_surface():
    """A point cloud over GEODESIC_MAX_POINTS is thinned and joined by k-NN edges: one piece, and graph
    distances from a pole follow the great circle up to one ratio (k-NN paths zig-zag)."""
    sphere = trimesh.creation.icosphere(6)  # 40962 points on the unit sphere
    side = GeodesicSide.build(np.asarray(sphere.vertices), None)
    assert len(side.points) == GEODESIC_MAX_POINTS
    pole = int(np.argmax(side.points[:, 2]))
    graph_distance = side.distances(np.array([pole]))[0]
    great_circle = np.arccos(np.clip(side.points @ side.points[pole], -1, 1))
    far = great_circle > 0.5
    ratio = graph_distance[far] / great_circle[far]
    assert np.isfinite(graph_distance).all()
    assert 1.0 <= np.median(ratio) < 1.3 and np.percentile(ratio, 95) / np.percentile(ratio, 5) < 1.15


def test_bridge_pieces_join_every_piece_where_they_come_closest():
    """Four spheres in two far-apart pairs: each piece's nearest is its partner, so a single round of
    nearest links would leave two groups; the pieces end as one, through their closest points."""
    spheres = []
    for x in [0.0, 0.3, 2.0, 2.3]:
        s = trimesh.creation.icosphere(2, radius=0.1)
        s.apply_translation([x, 0.0, 0.0])
        spheres.append(s)
    mesh = trimesh.util.concatenate(spheres)
    graph = surface_graph(mesh.vertices, mesh.faces, 0.05)
    bridged = bridge_pieces(mesh.vertices, graph)
    assert csgraph.connected_components(graph, directed=False)[0] == 4
    assert csgraph.connected_components(bridged, directed=False)[0] == 1
    added = bridged - graph
    assert added.nnz == 6 and np.allclose(sorted(set(np.round(added.data, 6))), [0.1, 1.5], atol=0.02)


@pytest.fixture(scope="module")
def swung_legs():
    rest, swung = legged_body(0.0), legged_body(0.75)
    diag = np.linalg.norm(np.ptp(swung.vertices, axis=0))
    feet = legged_body_feet(rest)

    def foot_errors(result) -> list[float]:
        return [float(np.linalg.norm(result.vertices[f].mean(0) - swung.vertices[f].mean(0)) / diag * 100)
                for f in feet]
    return rest, swung, foot_errors


def test_local_matching_alone_puts_each_leg_on_the_other(swung_legs):
    """The premise of the next test: without the global step the feet end far from their places."""
    rest, swung, foot_errors = swung_legs
    result = solver.register(rest, swung, {"global_matching": False})
    assert min(foot_errors(result)) > 15  # measured 28 % of the diagonal each
    assert result.global_matching == {}


def test_global_matching_puts_the_legs_back(swung_legs):
    """(The stretch refinement off: this compares the guided solve with and without its polish.)"""
    rest, swung, foot_errors = swung_legs
    result = solver.register(rest, swung, {"stretch_refinement": False})
    report = result.global_matching
    assert report["guided_solve"] and report["kept"] == "guided", report
    assert report["score_guided"] < 0.8 * report["score_first"]
    assert max(foot_errors(result)) < 8  # measured 5.1 and 4.6 %; the legs are cylinders, free to twist
    assert error_percent(result.vertices, swung.vertices).mean() < 4.5  # measured 3.0 (9.4 without)
    assert result.iterations == len(result.energy_history) == report["guided_iterations"]
    assert "guided_assembly" in result.timings and "guided_polish_assembly" in result.timings
    assert json.loads(json.dumps(result.metrics()))["global_matching"] == report
    # the polish (the softest stages again without the guides) ran and did not lose: measured 2.863 -> 2.828 %
    assert report["polish_iterations"] > 0
    unpolished = solver.register(rest, swung, {"guided_polish_stages": 0, "stretch_refinement": False})
    assert "polish_iterations" not in unpolished.global_matching
    assert (error_percent(result.vertices, swung.vertices).mean()
            <= error_percent(unpolished.vertices, swung.vertices).mean() + 0.005)


def test_global_matching_leaves_a_good_registration_alone():
    bar = bumpy_bar(3)
    bent = trimesh.Trimesh(bend(bar.vertices), bar.faces, process=False)
    result = solver.register(bar, bent)
    report = result.global_matching
    assert report["anchors"] >= 8 and report["guides"] > 150 and not report["guided_solve"], report
    assert report["disagreement"] <= 0.02
    assert error_percent(result.vertices, bent.vertices).mean() < 0.5
    unchecked = solver.register(bar, bent, {"global_matching": False})
    np.testing.assert_array_equal(result.vertices, unchecked.vertices)


def test_a_sequence_whose_template_is_in_another_pose_gets_the_global_step(swung_legs):
    """The template (legs hanging) against frames with the legs swung past each other: the sequence's
    first-frame registration runs the same check and guided solve as a pair registration."""
    rest, swung, foot_errors = swung_legs
    frames = [swung, legged_body(0.7)]
    result = solver.register_sequence(rest, frames)
    report = result.first_frame_global_matching
    assert report["guided_solve"] and report["kept"] == "guided", report
    assert max(foot_errors(result.frames[0])) < 8
    assert json.loads(json.dumps(result.metrics()))["first_frame_global_matching"] == report


def test_the_near_bound_finds_a_part_a_few_percent_off_against_precise_matches_only():
    """disagreeing(): 200 sampled points. Precise geodesic matches (gaps of a half-normal with median 0.002) with
    12 of them 0.04 off (a forearm left 4 % off) disagree at the near bound; the same 12 among imprecise matches
    (median 0.02, as on a resampled or noisy target) do not stand out and start no guided solve; matches over
    DISAGREEMENT_DISTANCE are counted at that bound as before."""
    rng = np.random.default_rng(3)
    precise = np.abs(rng.normal(0.0, 0.002 / 0.6745, 188))
    imprecise = np.abs(rng.normal(0.0, 0.02 / 0.6745, 188))
    limb = np.full(12, 0.04)
    off, bound, near = disagreeing(np.concatenate([precise, limb]), 200)
    assert off == 12 and bound == pytest.approx(NEAR_DISAGREEMENT_DISTANCE) and near
    assert disagreeing(np.concatenate([imprecise, limb]), 200)[0] == 0
    assert disagreeing(imprecise, 200)[0] == 0
    swapped = np.concatenate([precise, np.full(12, 0.3)])
    assert disagreeing(swapped, 200) == (12, DISAGREEMENT_DISTANCE, False)
    assert disagreeing(np.concatenate([precise, limb[:4]]), 200)[0] == 0  # too few to act on
