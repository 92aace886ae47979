"""The deformreg command: local register (with files, and the built-in demo) and submit against a server."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from .helpers import FAST, child_env, load_glb, ply_bytes, sphere, squashed


def _run(args, cwd, timeout=120):
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=child_env())


def _write_inputs(tmp_path):
    source = sphere()
    (tmp_path / "source.ply").write_bytes(ply_bytes(source))
    (tmp_path / "target.ply").write_bytes(ply_bytes(squashed(source)))
    (tmp_path / "params.json").write_text(json.dumps(FAST))
    (tmp_path / "landmarks.txt").write_text("0 0.0 0.0 0.9\n10 0.1 0.2 0.9\n")
    return source


def _check_outputs(glb, json_path, source):
    mesh = load_glb(glb.read_bytes())
    assert len(mesh.vertices) == len(source.vertices)
    np.testing.assert_array_equal(mesh.faces, source.faces)
    doc = json.loads(json_path.read_text())
    assert set(doc) == {"vertices", "correspondences", "metrics"}
    np.testing.assert_allclose(mesh.vertices, doc["vertices"], atol=1e-5)


def test_register_locally(tmp_path):
    source = _write_inputs(tmp_path)
    r = _run(["register", "source.ply", "target.ply", "-o", "out.glb", "--json", "out.json",
              "--params", "params.json", "--landmarks", "landmarks.txt"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "stiffness stage 1/2" in r.stderr  # the progress line names the stage
    _check_outputs(tmp_path / "out.glb", tmp_path / "out.json", source)


def test_register_reports_bad_input(tmp_path):
    (tmp_path / "bad.ply").write_bytes(b"ply\ngarbage")
    (tmp_path / "params.json").write_text('{"speed": 3}')
    _write_inputs(tmp_path)
    r = _run(["register", "bad.ply", "target.ply"], tmp_path)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "params.json").write_text('{"speed": 3}')
    r = _run(["register", "source.ply", "target.ply", "--params", "params.json"], tmp_path)
    assert r.returncode == 2 and "speed" in r.stderr and "Traceback" not in r.stderr


def test_demo_runs_with_no_arguments(tmp_path):
    r = _run(["register"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "error against the known deformation" in r.stdout
    assert (tmp_path / "deformreg-demo.glb").stat().st_size > 0
    doc = json.loads((tmp_path / "deformreg-demo.json").read_text())
    assert len(doc["vertices"]) == len(load_glb((tmp_path / "deformreg-demo.glb").read_bytes()).vertices)


def test_submit_waits_and_downloads(make_server, tmp_path):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_API_KEYS='["s3cret"]')
    source = _write_inputs(tmp_path)
    denied = _run(["submit", "source.ply", "target.ply", "--server", server.url], tmp_path)
    assert denied.returncode == 1 and "401" in denied.stderr
    r = _run(["submit", "source.ply", "target.ply", "--server", server.url, "--params", "params.json",
              "--landmarks", "landmarks.txt", "--api-key", "s3cret", "--wait", "-o", "r.glb", "--json", "r.json"],
             tmp_path)
    assert r.returncode == 0, r.stderr
    assert "succeeded" in r.stdout
    _check_outputs(tmp_path / "r.glb", tmp_path / "r.json", source)


def test_register_sequence_command(tmp_path):
    """deformreg register-sequence on three frames of a bent bar writes per-frame results in template order."""
    import json
    import subprocess
    import sys

    import numpy as np
    import trimesh

    from service.cli.demo import bend, bumpy_bar

    bar = bumpy_bar(2)
    paths = []
    for i, radius in enumerate([50.0, 6.0, 3.5]):
        frame = trimesh.Trimesh(bend(np.asarray(bar.vertices), radius), bar.faces, process=False)
        path = tmp_path / f"frame{i}.ply"
        frame.export(path)
        paths.append(str(path))
    out, glb = tmp_path / "seq.json", tmp_path / "seq.glb"
    done = subprocess.run([sys.executable, "-m", "service.cli", "register-sequence", *paths, "-o", str(out),
                           "--glb", str(glb), "--frame-rate", "4", "--threads", "1"], capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert len(result["frames"]) == 3 and result["metrics"]["threads"] == 1
    # the service's result.json: the template (the first frame here) and the graph's rest nodes too
    assert set(result) == {"template", "frames", "node_trajectories", "node_rest", "metrics"}
    np.testing.assert_allclose(result["template"]["vertices"], bend(np.asarray(bar.vertices), 50.0), atol=1e-6)
    assert np.asarray(result["node_rest"]).shape == np.asarray(result["node_trajectories"]).shape[1:]
    from service.exports.gltf_animation import accessor_array, read_glb
    gltf, blob = read_glb(glb.read_bytes())
    assert len(gltf["meshes"][0]["primitives"][0]["targets"]) == 3
    times = accessor_array(gltf, blob, gltf["animations"][0]["samplers"][0]["input"])
    np.testing.assert_allclose(np.ravel(times), [0.0, 0.25, 0.5])
    for i, frame in enumerate(result["frames"]):
        truth = bend(np.asarray(bar.vertices), [50.0, 6.0, 3.5][i])
        vertices = np.asarray(frame["vertices"])
        assert vertices.shape == truth.shape
        diag = np.linalg.norm(np.ptp(truth, axis=0))
        assert np.linalg.norm(vertices - truth, axis=1).mean() < 0.01 * diag
    assert np.asarray(result["node_trajectories"]).shape[0] == 3


def test_submit_sequence_waits_and_downloads_the_animation(make_server, tmp_path):
    """deformreg submit --sequence: frames uploaded, a sequence job run on the server, the animated GLB
    (a morph target per frame) and the per-frame JSON downloaded."""
    import trimesh

    from service.exports.gltf_animation import read_glb

    server = make_server(DEFORMREG_WORKERS=1)
    template = sphere(2)
    names = []
    for k in range(3):
        v = np.asarray(template.vertices) * [1.0 + 0.05 * k, 1.0, 1.0]
        name = f"frame{k}.ply"
        (tmp_path / name).write_bytes(ply_bytes(trimesh.Trimesh(v, template.faces, process=False)))
        names.append(name)
    (tmp_path / "seq.json").write_text(json.dumps({"registration": FAST}))
    wrong = _run(["submit", "frame0.ply", "--server", server.url], tmp_path)
    assert wrong.returncode == 2 and "--sequence" in wrong.stderr
    r = _run(["submit", "--sequence", *names, "--server", server.url, "--params", "seq.json", "--wait",
              "--frame-rate", "5", "-o", "anim.glb"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "3 frames" in r.stdout
    gltf, _ = read_glb((tmp_path / "anim.glb").read_bytes())
    assert len(gltf["meshes"][0]["primitives"][0]["targets"]) == 3
    assert gltf["animations"][0]["channels"][0]["target"]["path"] == "weights"
    doc = json.loads((tmp_path / "anim.json").read_text())
    assert len(doc["frames"]) == 3 and len(doc["frames"][2]["vertices"]) == len(template.vertices)


def _run_here(args, cwd, monkeypatch, capsys) -> tuple[int, str]:
    """(exit code, stderr) of the CLI's main() run in this process: what `python -m service.cli` runs, without a
    new interpreter, for the usage errors that end before any work."""
    from service.cli.main import main
    monkeypatch.chdir(cwd)
    try:
        code = main(args)
    except SystemExit as exc:                        # argparse's own errors
        code = exc.code
    return code, capsys.readouterr().err


def test_sequence_commands_refuse_bad_options_before_any_work(tmp_path, monkeypatch, capsys):
    """register-sequence and submit (--sequence or a pair): --urshape with --template, a missing output folder, a
    frame rate out of range, a missing frame file and --landmarks (not a sequence option) are usage errors (exit 2)
    before any solve or upload (the server at port 9 is never reached). The first runs as a command, the others in
    this process."""
    (tmp_path / "f0.ply").write_bytes(ply_bytes(sphere(1)))
    cases = [
        (["register-sequence", "f0.ply", "--template", "f0.ply", "--urshape"], "--urshape"),
        (["register-sequence", "f0.ply", "-o", "no/such/folder/seq.json"], "does not exist"),
        (["register-sequence", "f0.ply", "--glb", "no/such/folder/seq.glb"], "does not exist"),
        (["register-sequence", "f0.ply", "--frame-rate", "inf"], "--frame-rate"),
        (["register-sequence", "f0.ply", "--glb", "seq.glb", "--frame-rate", "1e-300"], "--frame-rate"),
        (["submit", "--sequence", "f0.ply", "--frame-rate", "1e-40", "--server", "http://127.0.0.1:9"],
         "--frame-rate"),
        (["submit", "--sequence", "f0.ply", "--wait", "-o", "no/such/folder/s.glb", "--server", "http://127.0.0.1:9"],
         "does not exist"),
        (["submit", "f0.ply", "f0.ply", "--wait", "--json", "no/such/folder/r.json", "--server",
          "http://127.0.0.1:9"], "does not exist"),
        (["register-sequence", "f0.ply", "--threads", "0"], "--threads"),
        (["submit", "--sequence", "f0.ply", "--template", "f0.ply", "--urshape", "--server", "http://127.0.0.1:9"],
         "--urshape"),
        (["submit", "--sequence", "f0.ply", "gone.ply", "--server", "http://127.0.0.1:9"], "gone.ply"),
        (["submit", "--sequence", "f0.ply", "--landmarks", "f0.ply", "--server", "http://127.0.0.1:9"],
         "--landmarks"),
    ]
    r = _run(cases[0][0], tmp_path, timeout=60)
    assert r.returncode == 2 and cases[0][1] in r.stderr, (cases[0][0], r.returncode, r.stderr)
    for args, says in cases[1:]:
        code, stderr = _run_here(args, tmp_path, monkeypatch, capsys)
        assert code == 2 and says in stderr, (args, code, stderr)
    assert not list(tmp_path.glob("*.json"))
