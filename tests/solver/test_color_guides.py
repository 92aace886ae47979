"""Color-consistent guides (solver.color_guides): geodesic matches moved onto the target point whose colors around
it match, and left where they are on a flat color."""
import numpy as np
import trimesh

import solver.stretch
from solver.color_guides import ColorSupport, color_consistent_guides, standardized_luminance
from solver.geodesic_match import GeodesicMatches

from .shapes import sinusoid_field


def _textured_sphere(subdivisions=5, seed=5):
    """Unit-diagonal sphere vertices (V, 3) and colors (V, 3) of a texture with wavelengths of 4-16 % of the
    diagonal (the scales the descriptor is built for)."""
    mesh = trimesh.creation.icosphere(subdivisions)
    points = np.asarray(mesh.vertices) / (2 * np.sqrt(3))
    colors = sinusoid_field(points, seed, (0.04, 0.08, 0.16), 0.3)
    colors -= colors.min(axis=0)
    return points, colors / colors.max(axis=0)


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _guides_off_by(points, offset, count=60, seed=0):
    """Guides of `count` vertices, each matched to the vertex `offset` (solver units) away along the surface,
    and the true match of each."""
    rng = np.random.default_rng(seed)
    queries = rng.choice(len(points), count, replace=False)
    moved = []
    for q in queries:
        turn = _rotation(np.cross(points[q], rng.normal(size=3)), offset / np.linalg.norm(points[q]))
        moved.append(np.argmin(np.linalg.norm(points - turn @ points[q], axis=1)))
    return GeodesicMatches(queries, points[np.array(moved)], 8), points[queries]


def _errors(guides, truth):
    return np.linalg.norm(guides.points - truth, axis=1)


def test_guides_two_percent_off_are_moved_onto_their_true_points():
    points, colors = _textured_sphere()
    guides, truth = _guides_off_by(points, 0.02)
    fixed, moved = color_consistent_guides(points, colors, points, colors, guides)
    assert np.median(_errors(guides, truth)) > 0.015
    assert moved > 0.8
    assert np.median(_errors(fixed, truth)) < 1e-9        # the same vertices on both sides: exactly
    assert np.mean(_errors(fixed, truth) < 0.005) > 0.85


def test_a_gain_offset_and_rotation_of_the_target_change_nothing():
    points, colors = _textured_sphere()
    guides, truth = _guides_off_by(points, 0.02)
    rot = _rotation([1.0, 2.0, 0.5], 2.0)
    turned = GeodesicMatches(guides.source_index, guides.points @ rot.T, guides.anchors)
    fixed, _ = color_consistent_guides(points, colors, points @ rot.T, 0.8 * colors + 0.12, turned)
    plain, _ = color_consistent_guides(points, colors, points, colors, guides)
    np.testing.assert_allclose(fixed.points, plain.points @ rot.T, atol=1e-9)


def test_a_point_cloud_target_of_other_samples_still_gets_closer_guides():
    """Random samples, not the source's vertices (their colors sampled from the same field)."""
    points, colors = _textured_sphere()
    rng = np.random.default_rng(3)
    cloud = rng.normal(size=(len(points), 3))
    cloud *= np.linalg.norm(points[0]) / np.linalg.norm(cloud, axis=1, keepdims=True)
    cloud_colors = sinusoid_field(cloud, 5, (0.04, 0.08, 0.16), 0.3)
    reference = sinusoid_field(points, 5, (0.04, 0.08, 0.16), 0.3)
    low, high = reference.min(axis=0), reference.max(axis=0)
    guides, truth = _guides_off_by(points, 0.02)
    nearest = np.argmin(np.linalg.norm(cloud[None] - guides.points[:, None], axis=2), axis=1)
    on_cloud = GeodesicMatches(guides.source_index, cloud[nearest], guides.anchors)
    fixed, _ = color_consistent_guides(points, colors, cloud, (cloud_colors - low) / (high - low), on_cloud)
    assert np.median(_errors(fixed, truth)) < 0.8 * np.median(_errors(on_cloud, truth))


def test_on_a_flat_color_no_guide_moves():
    points, _ = _textured_sphere()
    flat = np.full((len(points), 3), 0.4)
    guides, _ = _guides_off_by(points, 0.02)
    fixed, moved = color_consistent_guides(points, flat, points, flat, guides)
    assert moved == 0.0
    np.testing.assert_array_equal(fixed.points, guides.points)


def test_descriptors_of_a_constant_color_are_its_value_with_no_gradient_and_a_flat_input_has_no_luminance():
    points, colors = _textured_sphere(4)
    support = ColorSupport(points, standardized_luminance(colors))
    out = support.descriptors(points[:10])
    assert out.shape == (10, 8)
    support.luminance[:] = 1.5
    flat = support.descriptors(points[:10])
    np.testing.assert_allclose(flat[:, 0::2], 1.5)
    np.testing.assert_allclose(flat[:, 1::2], 0.0, atol=1e-12)
    assert standardized_luminance(np.full((50, 3), 0.7)) is None


def test_the_defaults_find_a_textured_spheres_spin_by_the_color_guides(monkeypatch):
    """A 12° spin of a textured sphere along itself: geometry cannot see it, and the guided solve of the global
    matching with geodesic guides alone ends about 1 % off; with the guides moved by the colors it is exact. (The
    stretch refinement's colored polish, solver.stretch.COLORED_POLISH, also ends exact from the 1 % result, so the
    comparison without the color guides runs without it.)"""
    from solver import Surface, register
    mesh = trimesh.creation.icosphere(3)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    tex = sinusoid_field(v, 3, (0.25, 0.5, 1.0), 0.3)
    tex = (tex - tex.min(axis=0)) / np.ptp(tex, axis=0)
    spun = v @ _rotation([0.0, 0.0, 1.0], np.radians(12.0)).T
    diagonal = np.linalg.norm(np.ptp(spun, axis=0))
    colored = register(Surface(v, f, tex), Surface(spun, f, tex))
    report = colored.metrics()["global_matching"]
    assert 0.5 < report["color_guides_moved"] <= 1.0 and report["kept"] == "guided"
    assert np.linalg.norm(colored.vertices - spun, axis=1).mean() / diagonal < 1e-6
    monkeypatch.setattr(solver.stretch, "COLORED_POLISH", False)
    off = register(Surface(v, f, tex), Surface(spun, f, tex), {"color_guides": False})
    assert np.linalg.norm(off.vertices - spun, axis=1).mean() / diagonal > 0.005
    assert "color_guides_moved" not in off.metrics()["global_matching"]
    one_side = register(Surface(v, f, tex), Surface(spun, f))
    assert "color_guides_moved" not in one_side.metrics()["global_matching"]


def test_a_flat_source_against_a_textured_target_moves_nothing():
    points, colors = _textured_sphere()
    guides, _ = _guides_off_by(points, 0.02)
    flat = np.full((len(points), 3), 0.4)
    for src_colors, tgt_colors in [(flat, colors), (colors, flat)]:
        fixed, moved = color_consistent_guides(points, src_colors, points, tgt_colors, guides)
        assert moved == 0.0
        np.testing.assert_array_equal(fixed.points, guides.points)


def test_a_mostly_white_texture_is_still_compared():
    """Over half the vertices one exact color (a white background): the MAD is 0, the spread falls back to the
    standard deviation, and the textured rest still moves its guides onto their true points."""
    points, colors = _textured_sphere()
    white = points[:, 2] > -0.05
    assert white.mean() > 0.5
    colors = np.where(white[:, None], 1.0, colors)
    guides, truth = _guides_off_by(points, 0.02, count=200)
    textured = ~white[guides.source_index] & (points[guides.source_index, 2] < -0.12)
    fixed, moved = color_consistent_guides(points, colors, points, colors, guides)
    assert moved > 0.1
    assert np.median(_errors(fixed, truth)[textured]) < 1e-9
