"""The benchmark's own logic on known cases: metrics, case variants, the rigid baseline, the runner, the report.

No real data needed; the solver is not called (the runner is tested with the rigid baseline).
"""
import json
import math

import numpy as np
import pytest
import trimesh

from bench import metrics, synthetic
from bench.case import Case, crop_mesh, farthest_point_indices
from bench.methods import Options, kabsch, rigid_icp
from bench.report import markdown, ratios, to_json
from bench.runner import RunRecord, run_isolated


def _case(src, faces, tgt, tgt_faces=None, gt=None):
    gt = tgt if gt is None else gt
    return Case(name="t/x", group="synthetic", description="", source_vertices=src, source_faces=faces,
                target_vertices=tgt, target_faces=tgt_faces, gt_vertices=gt, gt_faces=faces,
                diagonal=float(np.linalg.norm(np.ptp(gt, axis=0))))


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_perfect_result_scores_zero():
    v, f = _sphere()
    s = metrics.score(v, _case(v * 0.9, f, v, f))
    assert s["mean"] == 0 and s["p95"] == 0 and s["under_1"] == 100 and s["flipped"] == 0
    assert s["chamfer"] == pytest.approx(0, abs=1e-12)


def test_error_is_percent_of_diagonal():
    v, f = _sphere()
    case = _case(v, f, v, f)
    shift = 0.02 * case.diagonal
    s = metrics.score(v + [shift, 0, 0], case)
    assert s["mean"] == pytest.approx(2.0) and s["p95"] == pytest.approx(2.0)
    assert s["under_1"] == 0 and s["under_5"] == 100


def test_mirrored_sheet_is_all_flipped():
    g = trimesh.creation.box(extents=(1, 1, 1))
    v, f = np.asarray(g.vertices), np.asarray(g.faces)
    top = f[(v[f][:, :, 2] > 0).all(axis=1)]          # the two triangles of the z = +0.5 face
    s = metrics.score(v * [-1, 1, 1], _case(v, top, v, top))   # a mirror reverses every triangle there
    assert s["flipped"] == pytest.approx(100.0)


def test_one_pushed_through_vertex_flips_its_fan():
    v, f = _sphere()
    out = v.copy()
    out[0] *= -0.5                       # through the centre: its triangles turn inside out
    s = metrics.score(out, _case(v, f, v, f))
    fan = np.mean((f == 0).any(axis=1)) * 100
    assert 0 < s["flipped"] <= fan + 1e-9


def test_score_rejects_wrong_shape_and_nan():
    v, f = _sphere()
    case = _case(v, f, v, f)
    with pytest.raises(ValueError):
        metrics.score(v[:-1], case)
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError):
        metrics.score(bad, case)


def test_crop_removes_the_fraction_and_keeps_a_valid_mesh():
    v, f = _sphere()
    cv, cf = crop_mesh(v, f, 0.3)
    assert 0.6 * len(v) <= len(cv) <= 0.72 * len(v)
    assert cf.min() >= 0 and cf.max() < len(cv)


def test_farthest_points_are_spread():
    v, _ = _sphere()
    idx = farthest_point_indices(v, 12)
    assert len(set(idx.tolist())) == 12
    d = np.linalg.norm(v[idx][:, None] - v[idx][None], axis=-1) + np.eye(12) * 9
    assert d.min() > 0.5


@pytest.mark.parametrize("variant", synthetic.VARIANTS)
def test_synthetic_variants_have_ground_truth(variant):
    case = synthetic.builders("small", None)[f"synthetic/bend/{variant}"]()
    assert case.gt_vertices.shape == case.source_vertices.shape
    assert (case.target_kind == "points") == (variant in ("resampled", "noise", "outliers"))
    if variant == "same":
        np.testing.assert_array_equal(case.target_vertices, case.gt_vertices)
    if variant == "outliers":
        assert len(case.target_vertices) == pytest.approx(len(case.source_vertices) / 0.9, abs=2)
    assert metrics.initial(case)["mean"] > 1.0        # the deformation is not trivial


def test_kabsch_and_rigid_icp_recover_a_rigid_motion():
    v, _ = _sphere()
    v = v * [2.0, 1.0, 0.5]
    angle = 0.3
    r = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = v @ r.T + [0.1, -0.2, 0.05]
    r_est, t_est = kabsch(v, moved)
    np.testing.assert_allclose(r_est, r, atol=1e-10)
    out, _ = rigid_icp(v, moved, landmarks=(np.arange(0, len(v), 10), moved[::10]))
    np.testing.assert_allclose(out, moved, atol=1e-8)


def test_runner_measures_and_reports_failures():
    v, f = _sphere()
    case = _case(v, f, v + 0.01, f)
    rec, out = run_isolated(case, "rigid", Options(), timeout_s=120)
    assert rec.status == "ok" and rec.wall_s >= 0 and rec.peak_rss_mb > 0 and out.shape == v.shape
    broken = _case(v, f, np.zeros((0, 3)), gt=v)          # an empty target: the method raises
    rec, out = run_isolated(broken, "rigid", Options(), timeout_s=120)
    assert rec.status == "FAILED" and out is None and rec.reason


def test_report_shows_failed_rows_and_valid_json():
    v, f = _sphere()
    case = _case(v, f, v, f)
    summary = case.summary()
    summary["initial"] = metrics.initial(case)
    ok = RunRecord(case="t/x", method="ours", status="ok", wall_s=1.0, peak_rss_mb=100.0, iterations=3,
                   metrics=metrics.score(v, case))
    other = RunRecord(case="t/x", method="amberg", status="ok", wall_s=10.0, peak_rss_mb=100.0, iterations=3,
                      metrics=metrics.score(v + 0.01, case))
    failed = RunRecord(case="t/x", method="cpd", status="FAILED", reason="time cap: no result after 300 s")
    records = [ok, other, failed]
    from bench.machine import describe
    run = {"machine": describe(), "command": "python -m bench", "code": "test", "methods": ["ours", "amberg", "cpd"],
           "method_descriptions": {}, "options": {"timeout_s": 300}, "skipped": [], "cases": [summary],
           "_records": records, "ratios": ratios(records), "elapsed_s": 1.0}
    assert run["ratios"]["amberg"]["per_case"]["t/x"]["time"] == pytest.approx(0.1)
    text = markdown(run)
    assert "**FAILED**: time cap" in text and "| t/x |" in text
    data = json.loads(to_json(run))
    assert {r["method"] for r in data["results"]} == {"ours", "amberg", "cpd"}
    assert data["ratios"]["amberg"]["per_case"]["t/x"]["mean_error"] == 0 or math.isfinite(
        data["ratios"]["amberg"]["per_case"]["t/x"]["mean_error"])


def test_model_table_bolds_the_best_variant_and_variants_set_their_fields():
    from bench.methods import METHODS, MODEL_VARIANTS
    from bench.report import model_table
    cases = [{"name": "a"}, {"name": "b"}]
    rec = lambda c, m, mean: RunRecord(c, m, "ok", metrics={"mean": mean, "p95": 2 * mean})  # noqa: E731
    records = [rec("a", "ours", 1.0), rec("a", "ours-elastic", 0.5), rec("b", "ours", 0.3),
               RunRecord("b", "ours-elastic", "FAILED", reason="timeout"), rec("a", "amberg", 0.1)]
    table = model_table(cases, records).splitlines()
    assert table[0] == "| case | ours | ours-elastic |"
    assert table[2] == "| a | 1.00 (2.00) | **0.50 (1.00)** |"
    assert table[3] == "| b | **0.30 (0.60)** | FAILED |"
    import solver
    for name, fields in MODEL_VARIANTS.items():
        assert name in METHODS and fields and solver.RegistrationParams(**fields)


def test_limits_split_errors_and_measure_stretch():
    from bench.limits import error_split, vertex_stretch
    v, f = _sphere()
    normals = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals)
    case = _case(v, f, v, f)
    # moved 1 % of the diagonal along the true normals: all of the error is normal
    err, normal, tangential = error_split(v + 0.01 * case.diagonal * normals, case)
    np.testing.assert_allclose(err, 1.0, rtol=1e-9)
    np.testing.assert_allclose(normal, 1.0, rtol=1e-9)
    np.testing.assert_allclose(tangential, 0.0, atol=1e-9)
    # a tangential move: perpendicular to each normal
    side = np.cross(normals, [0.0, 0.0, 1.0])
    side[np.linalg.norm(side, axis=1) < 1e-6] = [1.0, 0.0, 0.0]
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    err, normal, tangential = error_split(v + 0.02 * case.diagonal * side, case)
    np.testing.assert_allclose(tangential, 2.0, rtol=1e-9)
    np.testing.assert_allclose(normal, 0.0, atol=1e-9)
    # stretch: 0 for a rotation, log(1.1) everywhere for a uniform 10 % scaling
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    np.testing.assert_allclose(vertex_stretch(v, v @ rot.T, f), 0.0, atol=1e-12)
    np.testing.assert_allclose(vertex_stretch(v, 1.1 * v, f), np.log(1.1), rtol=1e-9)


def test_faust_protocol_pairs_error_and_rotations():
    """bench.faust: the 90 pairs tr_reg_0i0 -> tr_reg_0ij, Fast_RNRR's normalized RMSE, uniform random rotations."""
    from bench import faust

    names = faust.pair_names()
    assert len(names) == 90 and len(set(names)) == 90
    assert names[0] == "000-001" and names[-1] == "090-099" and "050-050" not in names
    source = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    target = np.array([[0.0, 4.0, 0.0], [3.0, 4.0, 0.0]])            # joint box 3 x 4: diagonal 5
    vertices = target + [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]           # every vertex 1 off: RMSE 1
    assert faust.normalized_rmse(vertices, target, source, target) == pytest.approx(0.2)
    rng = np.random.default_rng(0)
    rots = np.array([faust.random_rotation(rng) for _ in range(2000)])
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    np.testing.assert_allclose(rots.mean(axis=0), np.zeros((3, 3)), atol=0.05)   # Haar: every entry has mean 0
