"""The CLI's messages, exactly: missing and unreadable inputs named, --params problems (unknown names with
the closest valid one, invalid values one a line, broken JSON where), -o by extension, the units of the
summary, the progress lines; and submit --wait --delete."""
from __future__ import annotations

import io
import json
import subprocess
import sys

import httpx
import numpy as np
import pytest
import trimesh

import solver
from service.cli import main as cli
from service.cli.inputs import OUTPUT_TYPES
from service.cli.sequence_cli import sequence_stage_name, sequence_summary
from service.cli.terminal import ProgressLine, progress_text

from .helpers import FAST, child_env, ply_bytes, sphere, squashed

REG_FIELDS = ", ".join(solver.RegistrationParams.model_fields)
SEQ_FIELDS = ", ".join(solver.SequenceParams.model_fields)


@pytest.fixture
def inputs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "source.ply").write_bytes(ply_bytes(sphere(2)))
    (tmp_path / "target.ply").write_bytes(ply_bytes(squashed(sphere(2))))
    (tmp_path / "bad.ply").write_bytes(b"garbage\n")
    (tmp_path / "fast.json").write_text(json.dumps(FAST))
    return tmp_path


def _errors(capsys, argv) -> tuple[int, list[str]]:
    code = cli.main(argv)
    return code, capsys.readouterr().err.splitlines()


@pytest.mark.parametrize("argv, message", [
    (["register", "nope.ply", "target.ply"], "source file not found: nope.ply"),
    (["register", "source.ply", "nope.obj"], "target file not found: nope.obj"),
    (["register", "bad.ply", "target.ply"],
     "source file bad.ply is not a readable geometry: could not parse the PLY file (Not a ply file!)"),
    (["register", "source.ply", "."], "target file . is a folder, not a file"),
    (["register", "source.ply", "target.ply", "--landmarks", "lm.txt"], "landmarks file not found: lm.txt"),
    (["register", "source.ply", "target.ply", "--params", "p.json"], "params file not found: p.json"),
    (["register-sequence", "source.ply", "nope.ply"], "frame file not found: nope.ply"),
    (["register-sequence", "source.ply", "--template", "nope.ply"], "template file not found: nope.ply"),
    (["register-sequence", "bad.ply"],
     "frame file bad.ply is not a readable geometry: could not parse the PLY file (Not a ply file!)"),
    (["submit", "nope.ply", "target.ply", "--server", "http://127.0.0.1:9"], "source file not found: nope.ply"),
    (["submit", "source.ply", "nope.ply", "--server", "http://127.0.0.1:9"], "target file not found: nope.ply"),
    (["submit", "--sequence", "source.ply", "nope.ply", "--server", "http://127.0.0.1:9"],
     "frame file not found: nope.ply"),
    (["submit", "--sequence", "source.ply", "--template", "nope.ply", "--server", "http://127.0.0.1:9"],
     "template file not found: nope.ply"),
])
def test_missing_and_unreadable_inputs_are_named(inputs, capsys, argv, message):
    code, err = _errors(capsys, argv)
    assert (code, err) == (2, [f"deformreg: error: {message}"])


def test_a_bad_landmarks_table(inputs, capsys):
    (inputs / "lm.txt").write_text("1 2 3\n")
    code, err = _errors(capsys, ["register", "source.ply", "target.ply", "--landmarks", "lm.txt"])
    assert (code, err) == (2, ["deformreg: error: landmarks file lm.txt is not a usable landmark table: "
                               "expected 2 or 4 columns, got 3"])


@pytest.mark.parametrize("command", [["register", "source.ply", "target.ply"], ["register"],
                                     ["submit", "source.ply", "target.ply", "--server", "http://127.0.0.1:9"]])
def test_an_unknown_parameter_gets_the_closest_name(inputs, capsys, command):
    (inputs / "p.json").write_text('{"stifness_end": 1}')
    code, err = _errors(capsys, [*command, "--params", "p.json"])
    assert (code, err) == (2, ["deformreg: error: --params p.json: unknown parameter 'stifness_end' (did you mean "
                               f"'stiffness_end'?); valid fields: {REG_FIELDS}"])
    (inputs / "p.json").write_text('{"zzz": 1}')
    code, err = _errors(capsys, [*command, "--params", "p.json"])
    assert err == [f"deformreg: error: --params p.json: unknown parameter 'zzz'; valid fields: {REG_FIELDS}"]


@pytest.mark.parametrize("command", [["register-sequence", "source.ply"],
                                     ["submit", "--sequence", "source.ply", "--server", "http://127.0.0.1:9"]])
def test_unknown_sequence_parameters_nested_too(inputs, capsys, command):
    (inputs / "p.json").write_text('{"refine_iteration": 1, "stiffness_end": 1, "registration": {"node_cout": 9}}')
    code, err = _errors(capsys, [*command, "--params", "p.json"])
    assert code == 2 and err == [
        "deformreg: error: --params p.json: unknown parameter 'refine_iteration' (did you mean 'refine_iterations'?); "
        f"valid fields: {SEQ_FIELDS}",
        "deformreg: error: --params p.json: unknown parameter 'stiffness_end' (did you mean "
        f"'registration.stiffness_end'?); valid fields: {SEQ_FIELDS}",
        "deformreg: error: --params p.json: unknown parameter 'registration.node_cout' (did you mean "
        f"'registration.node_count'?); valid fields of registration: {REG_FIELDS}"]


def test_invalid_values_one_line_each(inputs, capsys):
    (inputs / "p.json").write_text('{"stiffness_end": -1, "max_iterations": "x"}')
    code, err = _errors(capsys, ["register", "source.ply", "target.ply", "--params", "p.json"])
    assert (code, err) == (2, [
        "deformreg: error: --params p.json: stiffness_end: Input should be greater than 0 (got -1)",
        "deformreg: error: --params p.json: max_iterations: Input should be a valid integer, unable to parse string "
        'as an integer (got "x")'])
    (inputs / "p.json").write_text('{"registration": {"node_count": 0}}')
    code, err = _errors(capsys, ["register-sequence", "source.ply", "--params", "p.json"])
    assert (code, err) == (2, ["deformreg: error: --params p.json: registration.node_count: Input should be "
                               "greater than or equal to 4 (got 0)"])


@pytest.mark.parametrize("command", [["register", "source.ply", "target.ply"], ["register-sequence", "source.ply"],
                                     ["submit", "source.ply", "target.ply", "--server", "http://127.0.0.1:9"]])
def test_broken_json_says_what_and_where(inputs, capsys, command):
    (inputs / "p.json").write_text('{\n  "max_iterations": 5\n  "tolerance": 1e-6\n}')
    code, err = _errors(capsys, [*command, "--params", "p.json"])
    assert (code, err) == (2, ["deformreg: error: --params p.json: invalid JSON at line 3 column 3: "
                               "Expecting ',' delimiter"])
    (inputs / "p.json").write_text("[1, 2]")
    code, err = _errors(capsys, [*command, "--params", "p.json"])
    assert err == ["deformreg: error: --params p.json: expected a JSON object of parameters, got a list"]


@pytest.mark.parametrize("argv, message", [
    (["register", "source.ply", "target.ply", "-o", "out.stl"],
     "-o out.stl: unsupported output type '.stl'; supported: .glb, .gltf, .ply, .obj"),
    (["register", "source.ply", "target.ply", "-o", "out"],
     "-o out: unsupported output type (none); supported: .glb, .gltf, .ply, .obj"),
    (["register", "-o", "demo.fbx"], "-o demo.fbx: unsupported output type '.fbx'; supported: .glb, .gltf, .ply, .obj"),
    (["register", "source.ply", "target.ply", "--json", "out.txt"],
     "--json out.txt: unsupported output type '.txt'; supported: .json"),
    (["register-sequence", "source.ply", "--glb", "s.gltf"], "--glb s.gltf: unsupported output type '.gltf'; "
                                                             "supported: .glb"),
    (["register-sequence", "source.ply", "-o", "s.txt"], "-o s.txt: unsupported output type '.txt'; supported: .json"),
    (["submit", "source.ply", "target.ply", "--wait", "-o", "r.stl", "--server", "http://127.0.0.1:9"],
     "-o r.stl: unsupported output type '.stl'; supported: .glb, .gltf, .ply, .obj"),
    (["submit", "--sequence", "source.ply", "--wait", "-o", "s.ply", "--server", "http://127.0.0.1:9"],
     "-o s.ply: unsupported output type '.ply'; supported: .glb"),
    (["submit", "source.ply", "target.ply", "--delete", "--server", "http://127.0.0.1:9"],
     "--delete deletes the job once its results are downloaded: it needs --wait"),
])
def test_outputs_by_extension_refused_before_any_solve(inputs, capsys, argv, message):
    before = sorted(p.name for p in inputs.iterdir())
    code, err = _errors(capsys, argv)
    assert (code, err) == (2, [f"deformreg: error: {message}"])
    assert sorted(p.name for p in inputs.iterdir()) == before


@pytest.mark.parametrize("suffix", OUTPUT_TYPES)
def test_outputs_written_in_their_format(inputs, capsys, suffix):
    code = cli.main(["register", "source.ply", "target.ply", "--params", "fast.json", "-o", f"out{suffix}"])
    out = capsys.readouterr().out
    assert code == 0 and out.startswith(f"wrote out{suffix} and out.json\n")
    loaded = trimesh.load(inputs / f"out{suffix}", process=False, maintain_order=True)
    mesh = next(iter(loaded.geometry.values())) if isinstance(loaded, trimesh.Scene) else loaded
    doc = json.loads((inputs / "out.json").read_text())
    np.testing.assert_allclose(mesh.vertices, doc["vertices"], atol=1e-5)
    np.testing.assert_array_equal(mesh.faces, sphere(2).faces)


def test_a_point_cloud_result_as_obj_and_ply(inputs, capsys):
    cloud = trimesh.PointCloud(sphere(2).vertices)
    (inputs / "cloud.ply").write_bytes(cloud.export(file_type="ply"))
    assert cli.main(["register", "cloud.ply", "target.ply", "--params", "fast.json", "-o", "c.obj"]) == 0
    assert capsys.readouterr().out.startswith("wrote c.obj (a point cloud: vertices only) and c.json\n")
    lines = (inputs / "c.obj").read_text().splitlines()
    assert len(lines) == len(cloud.vertices) and all(line.startswith("v ") for line in lines)
    np.testing.assert_allclose([[float(x) for x in line.split()[1:]] for line in lines],
                               json.loads((inputs / "c.json").read_text())["vertices"])
    assert cli.main(["register", "cloud.ply", "target.ply", "--params", "fast.json", "-o", "c.ply"]) == 0
    assert len(trimesh.load(inputs / "c.ply").vertices) == len(cloud.vertices)


def test_summary_numbers_carry_their_units():
    metrics = {"iterations": 29, "converged": True, "matched_fraction": 0.677, "residual_mean": 0.003241,
               "residual_p95": 0.01135,
               "timings": {"prepare": 0.05, "rigid": 1.25, "deform": 2.0, "correspondences": 1.0}}
    assert cli.summary_lines(metrics, 3.5, 3.036) == [
        "solved in 3.50 s (prepare 0.05 s, rigid 1.25 s, deform 2.00 s): 29 deformation iterations, converged: the "
        "last stiffness stage met the tolerance",
        "matched 67.7 % of source points (weight > 0: a target point within the distance and normal-angle limits; "
        "the residuals below are over these)",
        "distance to the target: mean 0.003241 (0.11 % of the diagonal), p95 0.01135 (0.37 % of the diagonal); in "
        "source units (the target's bounding-box diagonal is 3.036)"]
    unmatched = {"iterations": 3, "converged": False, "matched_fraction": 0.0, "residual_mean": None}
    none = cli.summary_lines(unmatched, None, 1.0)
    assert none[0] == "solved: 3 deformation iterations, not converged: the last stiffness stage stopped at " \
                      "max_iterations"
    assert none[2] == "distance to the target: n/a (no source point matched)"
    assert sequence_summary([{"residual_mean": 0.01}, {"residual_mean": 0.03}], 2.0, 2.0) == (
        "2 frames in 2.00 s; distance to the frames (matched points, mean over the frames): 0.02 (1.00 % of frame 1's "
        "bounding-box diagonal), in source units")


def test_register_prints_units_and_named_progress(inputs):
    r = subprocess.run([sys.executable, "-m", "service.cli", "register", "source.ply", "target.ply", "--params",
                        "fast.json"], cwd=inputs, capture_output=True, text=True, timeout=120, env=child_env())
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[0] == "wrote source-registered.glb and source-registered.json"
    assert out[1].startswith("solved in ") and " s (prepare " in out[1]
    assert out[2].startswith("matched ") and " % of source points (weight > 0" in out[2]
    assert " % of the diagonal)" in out[3] and "in source units" in out[3]
    progress = r.stderr.splitlines()[1:]          # after the "source: ..., target: ..." line
    names = [line[:44].rstrip() for line in progress]
    assert names[0] == "rigid" and names[-1] == "finalize"
    assert "stiffness stage 1/2" in names and "stiffness stage 2/2" in names, names
    assert all(" iter   0 " not in line for line in progress)


def test_progress_lines_in_a_log_one_per_stage_with_its_iterations():
    out = io.StringIO()
    line = ProgressLine(out)
    for it in (1, 2, 3):
        line.update("level 1/2, stiffness stage 1/2", it, 1e-3 / it, 0.1 * it)
    line.update("global check", None, None, 0.7)
    line.close()
    assert out.getvalue().splitlines() == [
        "level 1/2, stiffness stage 1/2               iter   3  energy 3.333e-04   [######..............]  30.0 %",
        "global check                                                              [##############......]  70.0 %"]
    assert progress_text("finalize", 40, 2e-6, 1.0) == (
        "finalize                                     iter  40  energy 2.000e-06   [####################] 100.0 %")
    assert [sequence_stage_name(*a) for a in (("first", 0, 5), ("track", 2, 5), ("refine", 0, 5), ("fuse", 4, 5),
                                              ("finalize", 4, 5))] \
        == ["first frame", "tracking frame 3/5", "refinement pass 1", "fusing the template", "finalize"]


def test_submit_wait_delete_downloads_then_deletes(shared_server, inputs):
    r = subprocess.run([sys.executable, "-m", "service.cli", "submit", "source.ply", "target.ply", "--server",
                        shared_server.url, "--params", "fast.json", "--wait", "--delete", "-o", "r.ply"],
                       cwd=inputs, capture_output=True, text=True, timeout=120, env=child_env())
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    job_id = out[0].split()[1]
    assert out[0] == f"job {job_id} succeeded; wrote r.ply and r.json"
    assert out[2].startswith("matched ") and "in source units" in out[3]
    assert f"deleted job {job_id} and its results on the server" in r.stderr
    assert len(trimesh.load(inputs / "r.ply", process=False).vertices) == len(sphere(2).vertices)
    assert httpx.get(f"{shared_server.url}/v1/jobs/{job_id}").status_code == 404
