"""The photometric term (solver.photometric): color gradients, the term's Jacobian, and registrations that only
colors can solve."""
import numpy as np
import pytest
import trimesh

from solver import RegistrationParams, Surface, register
from solver.deformation import NodeTransforms, rodrigues
from solver.photometric import ColorField, color_gradients, color_residuals, color_term, gain_offset

from .fd import check_term
from .shapes import sinusoid_field


def _texture(points, seed=3, wavelengths=(0.25, 0.5, 1.0)):
    """(N, 3) colors in [0, 1]: random-phase sinusoids in 3D position."""
    out = sinusoid_field(points, seed, wavelengths, 0.3)
    out -= out.min(axis=0)
    return out / out.max(axis=0)


def _spun_sphere(angle_deg=12.0):
    mesh = trimesh.creation.icosphere(3)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    a = np.radians(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return v, f, v @ rot.T, _texture(v)


ALL_STAGES = {"color_max_stiffness": 100.0}
"""The photometric term in every stiffness stage: the spin is all tangential, only colors can find it."""


def _errors(result, truth):
    return np.linalg.norm(result.vertices - truth, axis=1) / np.linalg.norm(np.ptp(truth, axis=0))


def test_gradients_of_a_linear_field_on_a_plane_are_exact_and_tangent():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.random((200, 2)), np.zeros(200)])
    normals = np.tile([0.0, 0.0, 1.0], (200, 1))
    values = (pts @ np.array([0.7, -0.3, 5.0]))[:, None] + 0.2
    from scipy.spatial import cKDTree
    _, nb = cKDTree(pts).query(pts, k=9)
    grad = color_gradients(pts, normals, values, nb[:, 1:])
    np.testing.assert_allclose(grad[:, 0], np.tile([0.7, -0.3, 0.0], (200, 1)), atol=1e-9)


@pytest.mark.parametrize("channels", [1, 3])
def test_color_term_jacobian_and_residuals(channels):
    rng = np.random.default_rng(channels)
    m, u, k, p = 8, 40, 4, 60
    nodes = rng.normal(size=(m, 3))
    transforms = NodeTransforms(nodes, rodrigues(rng.normal(size=(m, 3)) * 0.5), rng.normal(size=(m, 3)) * 0.1)
    rest = rng.normal(size=(u, 3))
    nodes_of = np.stack([rng.choice(m, k, replace=False) for _ in range(u)])
    weights_of = rng.random((u, k))
    weights_of /= weights_of.sum(axis=1, keepdims=True)
    t = 30
    tgt_points = rng.normal(size=(t, 3))
    normals = rng.normal(size=(t, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    grads = rng.normal(size=(t, channels, 3))
    grads -= np.einsum("tci,ti->tc", grads, normals)[:, :, None] * normals[:, None, :]
    norms = np.linalg.norm(grads, axis=2)
    field = ColorField(rng.random((t, channels)), grads, norms, float(np.median(norms)))
    target_index = rng.integers(0, t, p)
    source_index = rng.integers(0, u, p)
    source_values = rng.random((p, channels))
    pair_weight = rng.random(p)
    moved = transforms.apply(rest[source_index], nodes_of[source_index], weights_of[source_index])
    term, pairs = color_term(field, tgt_points, target_index, source_index, source_values, pair_weight, moved, rest,
                             nodes_of, weights_of, m, 2.0, None)
    assert pairs == p
    check_term(term, transforms, rng, 6 * m)
    # its plane rows are the photometric residuals √w (c_s - C_t(p)), up to the sign
    expected = np.sqrt(2.0 / (channels * field.median_norm ** 2) * np.repeat(pair_weight, channels)) * \
        color_residuals(field, tgt_points, target_index, source_values, moved).ravel()
    rows = term.residuals(transforms)[: p * channels]          # the plane rows, pair by pair, channel by channel
    np.testing.assert_allclose(rows, -expected, rtol=1e-9, atol=1e-12)


def test_gain_offset_recovers_a_linear_change():
    rng = np.random.default_rng(1)
    src = rng.random((500, 1))
    gain, offset = gain_offset(src, 0.8 * src + 0.1)
    np.testing.assert_allclose(gain, [0.8], rtol=1e-9)
    np.testing.assert_allclose(offset, [0.1], atol=1e-9)


def test_spun_textured_sphere_needs_colors():
    v, f, spun, tex = _spun_sphere()
    plain = register(Surface(v, f), Surface(spun, f))
    colored = register(Surface(v, f, tex), Surface(spun, f, tex), ALL_STAGES)
    assert _errors(plain, spun).mean() > 0.02           # geometry cannot see a spin along itself
    assert _errors(colored, spun).mean() < 0.003
    assert colored.metrics()["color"]["used"] and colored.metrics()["color"]["pairs"] > 0
    assert plain.metrics()["color"] == {"used": False}


def test_spun_sphere_with_a_gain_and_offset_change_and_rgb_mode():
    v, f, spun, tex = _spun_sphere()
    changed = np.clip(0.8 * tex + 0.12, 0.0, 1.0)
    result = register(Surface(v, f, tex), Surface(spun, f, changed), ALL_STAGES)
    assert _errors(result, spun).mean() < 0.003
    assert result.metrics()["color"]["gain"][0] == pytest.approx(0.8, abs=0.05)
    rgb = register(Surface(v, f, tex), Surface(spun, f, changed), {**ALL_STAGES, "color_mode": "rgb"})
    assert _errors(rgb, spun).mean() < 0.003
    assert len(rgb.metrics()["color"]["gain"]) == 3


def test_colors_on_one_side_only_change_nothing():
    v, f, spun, tex = _spun_sphere()
    plain = register(Surface(v, f), Surface(spun, f))
    for src_colors, tgt_colors in [(tex, None), (None, tex)]:
        one = register(Surface(v, f, src_colors), Surface(spun, f, tgt_colors))
        np.testing.assert_array_equal(one.vertices, plain.vertices)
        np.testing.assert_array_equal(one.weights, plain.weights)
        assert one.metrics()["color"] == {"used": False}
    off = register(Surface(v, f, tex), Surface(spun, f, tex), RegistrationParams(color_weight=0.0))
    np.testing.assert_array_equal(off.vertices, plain.vertices)
