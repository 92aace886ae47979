"""The global matching step: geodesic descriptors from anchor pairs (solver.geodesic_match), and the
registration's guided second solve when a part locked onto the wrong target part."""
import numpy as np
import pytest
import trimesh

import solver
from solver.geodesic_match import (
    GeodesicSide,
    bridge_pieces,
    consistent_anchors,
    geodesic_matches,
    spread_sample,
)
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
    src = GeodesicSide.build(sheet.vertices, sheet.faces, spacing)
    tgt = GeodesicSide.build(target, sheet.faces, spacing)
    anchors = spread_sample(sheet.vertices, 32)  # exact pairs: the roll keeps vertex order
    queries = spread_sample(sheet.vertices, 200)
    found = geodesic_matches(src, tgt, anchors, anchors, queries, max_descriptor_gap=0.05)
    assert found.anchors == 32 and len(found.source_index) == len(queries)
    error = np.linalg.norm(found.points - target[found.source_index], axis=1)
    # graph geodesics overestimate diagonal paths; the match stays within about two grid steps
    assert error.mean() < 1.5 * spacing and error.max() < 4 * spacing


def test_bridge_pieces_reach_a_separate_piece_through_where_it_touches():
    a = trimesh.creation.box(extents=[1, 1, 1])
    b = trimesh.creation.box(extents=[1, 1, 1])
    b.apply_translation([1.0, 0.0, 0.0])  # touches a along the face x = 0.5
    both = trimesh.util.concatenate([a, b])
    graph = surface_graph(both.vertices, both.faces, 1.0)
    bridged = bridge_pieces(both.vertices, graph)
    from scipy.sparse import csgraph
    assert csgraph.connected_components(graph, directed=False)[0] == 2
    assert csgraph.connected_components(bridged, directed=False)[0] == 1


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
    rest, swung, foot_errors = swung_legs
    result = solver.register(rest, swung)
    report = result.global_matching
    assert report["guided_solve"] and report["kept"] == "guided", report
    assert report["score_guided"] < report["score_first"]
    assert max(foot_errors(result)) < 8  # measured 5.1 and 4.6 %; the legs are cylinders, free to twist
    assert error_percent(result.vertices, swung.vertices).mean() < 4.5  # measured 3.0 (9.4 without)
    assert result.metrics()["global_matching"] == report


def test_global_matching_leaves_a_good_registration_alone():
    bar = bumpy_bar(3)
    bent = trimesh.Trimesh(bend(bar.vertices), bar.faces, process=False)
    result = solver.register(bar, bent)
    report = result.global_matching
    assert report["anchors"] >= 8 and report["guides"] > 150 and not report["guided_solve"], report
    assert report["disagreement"] <= 0.02
    assert error_percent(result.vertices, bent.vertices).mean() < 0.5
