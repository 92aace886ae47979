"""Colors in sequences (solver.sequence.color): the photometric term in the tracking and the refinement.

A textured spheroid spinning about its long axis (and drifting sideways) is the sliding case: its geometry is the
same in every frame, so geometry alone cannot see the spin and the error grows with it, while the texture carries
the template along. Errors are in % of the bounding-box diagonal (mean over template vertices); the bounds are the
measured values with a margin, noted at each.
"""
import numpy as np
import pytest
import trimesh

import solver
from solver.sequence.color import color_report, with_sequence_colors
from solver.sequence.noise import residual_noise
from solver.sequence.params import SequenceParams
from solver.sequence.prepared import PreparedSequence

from .shapes import bend, bumpy_bar, sinusoid_field

FRAMES = 6
SPIN = 0.08
"""Radians of spin per frame: 0.04 of arc at the equator (1 % of the diagonal), 0.4 rad over the sequence."""
DRIFT = 0.02
"""Sideways translation per frame."""
AXES = np.array([1.0, 1.0, 2.0])


def _texture(points, seed=3, wavelengths=(0.6, 1.2)):
    """(N, 3) colors in [0, 1]: random-phase sinusoids in 3D position (wavelengths 14 and 28 % of the diagonal)."""
    return np.clip(0.5 + sinusoid_field(points, seed, wavelengths, 0.2) / 6.0, 0.0, 1.0)


def _spin(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def spinning():
    """The template (a 642-vertex spheroid mesh with vertex colors, rest pose), its true vertices per frame, and
    the frames: 2000 points sampled on a finer spheroid (so no tessellation gives the spin away), spun and moved,
    each point with the texture's color at its rest position."""
    coarse = trimesh.creation.icosphere(3)
    fine = trimesh.creation.icosphere(5)
    v, f = np.asarray(coarse.vertices) * AXES, np.asarray(coarse.faces)
    fine = trimesh.Trimesh(fine.vertices * AXES, fine.faces, process=False)
    truth, frames = [], []
    for t in range(FRAMES):
        rot, shift = _spin(SPIN * t), np.array([DRIFT * t, 0.0, 0.0])
        truth.append(v @ rot.T + shift)
        points = np.asarray(trimesh.sample.sample_surface(fine, 2000, seed=t)[0])
        frames.append((points @ rot.T + shift, _texture(points)))
    return (v, f, _texture(v)), truth, frames


def _run(spinning, colors: bool, params=None):
    (v, f, c), truth, frames = spinning
    template = solver.validate_surface(v, f, c if colors else None)
    surfaces = [solver.validate_surface(p, None, pc if colors else None) for p, pc in frames]
    result = solver.register_sequence(template, surfaces, {"keep_tracking": True, **(params or {})})
    diag = np.linalg.norm(np.ptp(v, axis=0))
    refined = [100 * np.linalg.norm(fr.vertices - g, axis=1).mean() / diag for fr, g in zip(result.frames, truth)]
    tracked = [100 * np.linalg.norm(fr.tracked_vertices - g, axis=1).mean() / diag
               for fr, g in zip(result.frames, truth)]
    return result, np.array(refined), np.array(tracked)


def test_colors_hold_a_spinning_spheroid_that_geometry_lets_slide(spinning):
    colored, refined, tracked = _run(spinning, colors=True)
    plain, plain_refined, _ = _run(spinning, colors=False)
    # geometry alone: the fit stays near the rest spin, the error grows with the spin, 1.3 % a frame
    # (measured 0.43 1.33 2.62 3.93 5.22 6.46)
    assert plain_refined[-1] > 5.0
    assert np.all(np.diff(plain_refined) > 0.8)
    # with the texture every frame stays within a fraction of one frame's spin and does not drift (measured refined
    # 0.52-0.67, tracked 0.50-0.63; bounds about 1.5x)
    assert refined.max() < 1.0, refined
    assert tracked.max() < 1.0, tracked
    assert refined[-1] < 0.15 * plain_refined[-1]
    report = colored.metrics()["color"]
    assert report["used"] and report["refine"]
    assert len(report["pairs"]) == FRAMES and min(report["pairs"]) > 1000      # of 2642 matched pairs per frame
    # one texture, one lighting: the gain and offset estimates stay near 1 and 0 (measured 0.88-0.94, 0.04-0.07)
    assert all(0.8 < g[0] < 1.1 for g in report["gain"]) and all(abs(o[0]) < 0.1 for o in report["offset"])
    assert plain.metrics()["color"] == {"used": False}


def test_the_refinement_may_leave_colors_out(spinning):
    result, refined, tracked = _run(spinning, colors=True, params={"refine_color": False})
    report = result.metrics()["color"]
    assert report["used"] and not report["refine"]
    assert report["pairs"] == [0] * FRAMES
    # the tracking carries the spin (tracked as above, 0.50-0.63); the refinement's geometry alone then has no cue
    # to slide it back by, and ARAP with the trajectory terms keep it (measured refined 0.41-0.51, below the colored
    # refinement's 0.52-0.67 here: the gain estimates of 0.88-0.94 bias that one)
    assert tracked.max() < 1.0 and refined.max() < 0.8, refined


@pytest.fixture(scope="module")
def bar_frames():
    bar = bumpy_bar(3)
    truth = [bend(bar.vertices, a) for a in np.linspace(0.1, 0.6, 4)]
    return bar, truth


def _vertices(result):
    return np.stack([f.vertices for f in result.frames])


def test_colorless_and_partly_colored_inputs_fit_as_without_colors(bar_frames):
    bar, truth = bar_frames
    colors = np.random.default_rng(0).uniform(size=(len(bar.vertices), 3))
    plain = solver.register_sequence(bar, [trimesh.Trimesh(v, bar.faces, process=False) for v in truth])
    assert plain.metrics()["color"] == {"used": False}

    def surfaces(colored):
        return [solver.validate_surface(v, bar.faces, colors if i in colored else None) for i, v in enumerate(truth)]

    template = solver.validate_surface(bar.vertices, bar.faces, colors)
    # the template and all frames but one colored: the term stays off everywhere, frame 0's registration included
    partly = solver.register_sequence(template, surfaces({0, 1, 2}))
    # all colored but color_weight 0
    off = solver.register_sequence(template, surfaces({0, 1, 2, 3}), {"registration": {"color_weight": 0.0}})
    for other in (partly, off):
        assert np.array_equal(_vertices(other), _vertices(plain))
        assert other.energy_history == plain.energy_history
        assert other.metrics()["color"] == {"used": False}
    colored = solver.register_sequence(template, surfaces({0, 1, 2, 3}))
    assert colored.metrics()["color"]["used"]
    assert not np.array_equal(_vertices(colored), _vertices(plain))


def test_sequence_color_switch_and_cached_targets_keep_colors(bar_frames):
    bar, truth = bar_frames
    colors = np.full((len(bar.vertices), 3), 0.5)
    template = solver.validate_surface(bar.vertices, bar.faces, colors)
    frames = [solver.validate_surface(v, bar.faces, colors) for v in truth]
    params = SequenceParams()
    assert with_sequence_colors(params, template, frames) is params
    off = with_sequence_colors(params, template, frames[:2] + [solver.validate_surface(truth[2], bar.faces)])
    assert off.registration.color_weight == 0.0 and params.registration.color_weight is None
    # frames sharing one connectivity are prepared from the cached one after the first: they keep their colors
    prepared = PreparedSequence(template, frames, None, params)
    for t in range(len(frames)):
        assert np.array_equal(prepared.target(t).colors, colors)
    assert color_report([[]], [[]], refined=False) == {"used": False}


def test_the_noise_measure_leaves_the_photometric_pairs_out():
    from solver.correspondence import Matches
    from solver.deformation import NodeTransforms
    from solver.matching import data_term

    rng = np.random.default_rng(1)
    rest = rng.normal(size=(200, 3))
    nodes = rest[:10]
    nodes_of = np.tile(np.arange(4), (200, 1))
    weights_of = np.full((200, 4), 0.25)
    normals = rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    matches = Matches(source_index=np.arange(200), target_index=np.arange(200),
                      points=rest + 0.01 * rng.normal(size=(200, 3)), normals=normals, weights=np.ones(200))
    weight = np.full(200, 1 / 200)
    transforms = NodeTransforms.identity(nodes)
    geometric = data_term(matches, weight, rest, nodes_of, weights_of, 10, 1.0, 0.1)
    # photometric pairs far off their planes (as color pairs are: along the color gradient)
    extra = (np.arange(100), rest[:100] + rng.normal(size=(100, 3)), normals[:100], np.full(100, 0.01))
    both = data_term(matches, weight, rest, nodes_of, weights_of, 10, 1.0, 0.1, extra)
    assert both.photometric.sum() == 100 and geometric.photometric is None
    assert residual_noise(both, transforms) == residual_noise(geometric, transforms)
    assert both.point_range(0, 100).photometric.sum() == 100


def test_an_urshape_takes_its_points_colors_from_their_frames(bar_frames):
    from .shapes import crop

    bar, truth = bar_frames
    colors = _texture(bar.vertices)
    part = crop(trimesh.Trimesh(truth[0], bar.faces, process=False), 0.75)      # frame 0 lacks the far end
    from scipy.spatial import cKDTree
    _, kept = cKDTree(truth[0]).query(part.vertices)                            # its vertices in the bar's order
    frames = [solver.validate_surface(part.vertices, part.faces, colors[kept])] + \
             [solver.validate_surface(v, bar.faces, colors) for v in truth[1:]]
    params = {"urshape": True, "urshape_method": "hierarchical", "refine_iterations": 1,
              "registration": {"stiffness_stages": 3, "max_iterations": 8}}
    result = solver.register_sequence(None, frames, params)
    assert result.metrics()["color"]["used"]
    origin = result.template_origin
    assert len(origin) > len(part.vertices) and (origin[len(part.vertices):, 0] > 0).all()
    from solver.sequence.template import with_origin_colors
    surface = with_origin_colors(solver.validate_surface(result.template_vertices, result.template_faces), origin,
                                 frames)
    expected = np.vstack([frames[t].colors[v] for t, v in origin])
    np.testing.assert_array_equal(surface.colors, expected)
    plain = [solver.validate_surface(f.vertices, f.faces) for f in frames]
    assert solver.register_sequence(None, plain, params).metrics()["color"] == {"used": False}


def test_the_stretch_refinement_keeps_the_colors_hold(spinning):
    """The elastic passes (refine_stretch) hold the photometric pairs too, as the ARAP refinement's do: the color
    report says the refinement ran them, and the texture still holds every frame (measured 0.61-0.73 %)."""
    result, refined, _ = _run(spinning, colors=True, params={"refine_stretch": "on"})
    assert result.metrics()["stretch"]["kept"] == "elastic"
    report = result.metrics()["color"]
    assert report["refine"] and min(report["pairs"]) > 1000
    assert refined.max() < 1.0, refined
